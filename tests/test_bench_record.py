import json

from pipeline.bench.record import write_bench


def test_bench_file_carries_the_machine_and_the_results(tmp_path):
    path = write_bench("demo", {"ratio": 2.5, "rows": [{"n": 1}]}, out_dir=tmp_path)
    payload = json.loads(path.read_text())
    assert path == tmp_path / "demo.json"
    assert payload["bench"] == "demo"
    assert payload["results"] == {"ratio": 2.5, "rows": [{"n": 1}]}
    machine = payload["machine"]
    assert machine["cores"] >= 1 and machine["cpu_model"]
    assert machine["versions"]["numpy"]  # installed, so its version is recorded
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically, no temp left
