"""`flexid bench ingest`'s decode rows on a short synthetic rig log: every case counts the same messages,
flexid's two paths agree bit for bit, and the ratios are the rows' own CPU seconds."""

from __future__ import annotations

import pytest

from pipeline.bench import ingest as bench_ingest
from pipeline.bench.scale_ingest import write_long_log


def test_mcap_decode_rows_agree_and_check_their_outputs(tmp_path):
    path = tmp_path / "rig.mcap"
    made = write_long_log(path, duration_s=3.0)
    decode = bench_ingest.mcap_decode(path, repeat=1)
    assert decode["checks"] == {
        "messages_equal": True,
        "flexid_columnar_equals_general_bit_for_bit": True,
        "limit_arrays_equal_flexid": True,
    }
    rows = {r["case"]: r for r in decode["rows"]}
    assert len(rows) == 5 and {r["messages"] for r in rows.values()} == {made["messages"]}
    limit = rows["columnar decode alone (the limit)"]["cpu_s"]
    for r in rows.values():
        assert r["ratio_to_limit"] == pytest.approx(r["cpu_s"] / limit, rel=1e-12)
    flexid = rows["flexid read_topics (columnar)"]["cpu_s"]
    assert decode["flexid_over_limit"] == pytest.approx(flexid / limit, rel=1e-12)
