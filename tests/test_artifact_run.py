"""`Artifact.run` on a hand-built two-input ONNX artifact (no export needed, so it runs in a second): the
session is opened once and reused, a feed already of the right dtype and layout goes to onnxruntime as it
is (outputs bit-equal to the bare session's), other feeds are converted, and a wrong feed is refused naming
the input."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from pipeline.artifacts import standalone
from pipeline.artifacts.standalone import Artifact, ArtifactError


def _artifact(folder):
    """y = x·w + bias, x (batch, 3), bias (batch, 2), float32; metadata as export writes its fields."""
    w = helper.make_tensor("w", TensorProto.FLOAT, [3, 2], [1.0, -2.0, 0.5, 3.0, -1.5, 0.25])
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["xw"]), helper.make_node("Add", ["xw", "bias"], ["y"])],
        "affine",
        [
            helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 3]),
            helper.make_tensor_value_info("bias", TensorProto.FLOAT, ["batch", 2]),
        ],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 2])],
        [w],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    folder.mkdir()
    onnx.save(model, folder / "model.onnx")
    digest = hashlib.sha256((folder / "model.onnx").read_bytes()).hexdigest()
    metadata = {
        "schema_version": standalone.SCHEMA_VERSION,
        "name": "affine",
        "formats": {"onnx": {"file": "model.onnx"}},
        "inputs": [
            {"name": "x", "dtype": "float32", "shape": ["batch", 3]},
            {"name": "bias", "dtype": "float32", "shape": ["batch", 2]},
        ],
        "outputs": [{"name": "y", "dtype": "float32", "shape": ["batch", 2]}],
        "files": {"model.onnx": digest},
    }
    (folder / "metadata.json").write_text(json.dumps(metadata))
    meta_digest = hashlib.sha256((folder / "metadata.json").read_bytes()).hexdigest()
    (folder / "SHA256SUMS").write_text(f"{digest}  model.onnx\n{meta_digest}  metadata.json\n")
    return folder


def test_one_session_serves_every_call_and_a_typed_feed_is_passed_as_it_is(tmp_path, monkeypatch):
    import onnxruntime

    opened = []
    real = onnxruntime.InferenceSession

    def counting(*args, **kwargs):
        opened.append(args[0])
        return real(*args, **kwargs)

    monkeypatch.setattr(onnxruntime, "InferenceSession", counting)
    artifact = Artifact(_artifact(tmp_path / "a"))
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 3)).astype(np.float32)
    bias = rng.normal(size=(4, 2)).astype(np.float32)
    expected = x.astype(np.float64) @ np.array([[1.0, -2.0], [0.5, 3.0], [-1.5, 0.25]]) + bias
    for _ in range(3):
        y = artifact.run(x=x, bias=bias)["y"]
        np.testing.assert_allclose(y, expected, rtol=1e-6)
    assert len(opened) == 1  # the session opened with the artifact, not per call
    assert artifact._check({"x": x, "bias": bias})["x"] is x  # no copy of a feed already typed
    bare = artifact._session.run(None, {"x": x, "bias": bias})[0]
    np.testing.assert_array_equal(artifact.run(x=x, bias=bias)["y"], bare)
    # float64, a transposed (non-contiguous) view, a list: converted, the same outputs to float32 rounding
    x_t = np.asfortranarray(x.astype(np.float64))
    assert not x_t.flags.c_contiguous
    np.testing.assert_array_equal(artifact.run(x=x_t, bias=bias.tolist())["y"], bare)


@pytest.mark.parametrize(
    "feed,match",
    [
        ({"x": np.zeros((1, 4), np.float32), "bias": np.zeros((1, 2), np.float32)}, "input x has shape"),
        ({"x": np.zeros((3,), np.float32), "bias": np.zeros((1, 2), np.float32)}, "input x has shape"),
        ({"x": np.zeros((1, 3), np.float32)}, r"missing \['bias'\]"),
        (
            {"x": np.zeros((1, 3), np.float32), "bias": np.zeros((1, 2)), "z": np.zeros(1)},
            r"unknown \['z'\]",
        ),
    ],
)
def test_a_wrong_feed_is_refused_naming_the_input(tmp_path, feed, match):
    artifact = Artifact(_artifact(tmp_path / "a"))
    with pytest.raises(ArtifactError, match=match):
        artifact.run(**feed)
