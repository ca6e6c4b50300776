"""Load and run an exported flexid artifact without flexid: the standard library, numpy, and onnxruntime (or
torch for the `torch.export` program). Copy this one file beside a controller, or run it as a script:

    python standalone.py models/export/inverse                 # verify checksums, run the self-test
    python standalone.py models/export/inverse --backend torch

An artifact folder holds `metadata.json` (inputs and outputs with units and shapes, assumptions, validation),
`model.onnx`, `model.pt2`, `examples.npz` (held-back inputs and the in-memory model's outputs) and
`SHA256SUMS` (`sha256sum -c SHA256SUMS` checks it too). Every file is checked against its sha256 before
anything is loaded; a mismatch is refused with the file's name.

This module must not import `pipeline`: the export tests run it in a process where that import fails.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

SUMS = "SHA256SUMS"
METADATA = "metadata.json"
SCHEMA_VERSION = "flexid.artifact/1"


class ArtifactError(Exception):
    """An artifact is incomplete, tampered with, or fed inputs it does not take."""


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


def verify(folder: Path | str) -> dict:
    """Check every file against SHA256SUMS and metadata.json's `files`; return the metadata."""
    folder = Path(folder)
    sums_path = folder / SUMS
    if not sums_path.is_file():
        raise ArtifactError(f"{folder}: {SUMS} missing; not a flexid artifact, or incomplete")
    listed = {}
    for number, line in enumerate(sums_path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        digest, _, name = line.partition("  ")
        if len(digest) != 64 or not name:
            raise ArtifactError(f"{sums_path}: line {number} is not '<sha256>  <file>'")
        if Path(name).name != name:
            raise ArtifactError(f"{sums_path}: line {number} names {name!r}, outside the artifact folder")
        listed[name] = digest
    if METADATA not in listed:
        raise ArtifactError(f"{sums_path}: does not list {METADATA}")
    for name, digest in listed.items():
        path = folder / name
        if not path.is_file():
            raise ArtifactError(f"{path}: listed in {SUMS} but missing")
        actual = sha256_file(path)
        if actual != digest:
            raise ArtifactError(
                f"{path}: sha256 {actual[:16]}… does not match {digest[:16]}… in {SUMS}: the file was changed "
                "after export; refusing to load it"
            )
    metadata = json.loads((folder / METADATA).read_text())
    if metadata.get("schema_version") != SCHEMA_VERSION:
        raise ArtifactError(
            f"{folder / METADATA}: schema_version {metadata.get('schema_version')!r}, expected {SCHEMA_VERSION}"
        )
    for name, digest in metadata["files"].items():
        if listed.get(name) != digest:
            raise ArtifactError(f"{folder / METADATA}: files.{name} does not match {SUMS}")
    return metadata


class Artifact:
    """A verified artifact, run by onnxruntime (`backend="onnxruntime"`) or torch (`backend="torch"`)."""

    def __init__(self, folder: Path | str, backend: str = "onnxruntime", threads: int = 1):
        self.folder = Path(folder)
        self.metadata = verify(self.folder)
        self.backend = backend
        self.input_names = [spec["name"] for spec in self.metadata["inputs"]]
        self.output_names = [spec["name"] for spec in self.metadata["outputs"]]
        # what every call checks, parsed once: name, dtype, shape, and the axes of fixed size
        self._input_set = set(self.input_names)
        self._input_specs = [
            (
                spec["name"],
                np.dtype(spec["dtype"]),
                spec["shape"],
                tuple((i, d) for i, d in enumerate(spec["shape"]) if isinstance(d, int)),
            )
            for spec in self.metadata["inputs"]
        ]
        formats = self.metadata["formats"]
        if backend == "onnxruntime":
            import onnxruntime as ort

            options = ort.SessionOptions()
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
            self._session = ort.InferenceSession(
                str(self.folder / formats["onnx"]["file"]), options, providers=["CPUExecutionProvider"]
            )
        elif backend == "torch":
            import torch

            torch.set_num_threads(threads)
            self._program = torch.export.load(str(self.folder / formats["torch_export"]["file"])).module()
        else:
            raise ArtifactError(f"backend {backend!r}: use onnxruntime or torch")

    def _check(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The feed: every input by name, as a C-contiguous array of its metadata dtype and shape. An array
        already so is passed as it is (no copy): a control loop that keeps its buffers pays only the checks."""
        if inputs.keys() != self._input_set:
            missing = [n for n in self.input_names if n not in inputs]
            extra = [n for n in inputs if n not in self.input_names]
            raise ArtifactError(
                f"{self.folder}: inputs {self.input_names} expected; missing {missing}, unknown {extra}"
            )
        out = {}
        for name, dtype, shape, fixed in self._input_specs:
            value = inputs[name]
            # `is`: numpy's built-in dtypes are singletons; any other (a byte-swapped float32) converts
            if value.__class__ is not np.ndarray or value.dtype is not dtype or not value.flags.c_contiguous:
                value = np.ascontiguousarray(value, dtype=dtype)
            got = value.shape
            if len(got) != len(shape):
                raise ArtifactError(f"{self.folder}: input {name} has shape {got}, expected {shape}")
            for axis, size in fixed:
                if got[axis] != size:
                    raise ArtifactError(f"{self.folder}: input {name} has shape {got}, expected {shape}")
            out[name] = value
        return out

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        """The outputs by name for one feed. The onnxruntime session (or the torch program) is the one
        opened with the artifact, reused by every call: opening one costs milliseconds, a call microseconds."""
        feed = self._check(inputs)
        if self.backend == "onnxruntime":
            values = self._session.run(self.output_names, feed)
        else:
            import torch

            with torch.no_grad():
                result = self._program(*(torch.from_numpy(feed[n]) for n in self.input_names))
            result = result if isinstance(result, tuple | list) else (result,)
            values = [r.numpy() for r in result]
        return dict(zip(self.output_names, values, strict=True))


def self_test(folder: Path | str, backend: str = "onnxruntime") -> dict:
    """Run the artifact on its examples.npz and compare with the in-memory model's outputs stored there."""
    artifact = Artifact(folder, backend)
    examples = np.load(Path(folder) / artifact.metadata["examples"]["file"])
    feed = {n: examples[f"input.{n}"] for n in artifact.input_names}
    outputs = artifact.run(**feed)
    worst = {
        n: float(np.max(np.abs(outputs[n].astype(float) - examples[f"output.{n}"].astype(float))))
        for n in outputs
    }
    tolerance = artifact.metadata["examples"]["tolerance"]
    return {
        "artifact": artifact.metadata["name"],
        "backend": backend,
        "rows": int(feed[artifact.input_names[0]].shape[0]),
        "max_abs_error": worst,
        "tolerance": tolerance,
        "ok": all(worst[n] <= tolerance[n] for n in worst),
        "pipeline_imported": "pipeline" in sys.modules and sys.modules["pipeline"] is not None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Verify and self-test a flexid artifact folder without flexid."
    )
    parser.add_argument("folder", type=Path)
    parser.add_argument("--backend", choices=["onnxruntime", "torch"], default="onnxruntime")
    args = parser.parse_args(argv)
    try:
        report = self_test(args.folder, args.backend)
    except ArtifactError as error:
        print(f"artifact refused: {error}", file=sys.stderr)
        return 2
    print(json.dumps(report))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
