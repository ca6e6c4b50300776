"""The stages of dvc.yaml as a sweep trial runs them: the same `flexid` command, with every output moved into
the trial's own folder and every input read from the repository (or from an earlier stage of the same trial).

dvc.yaml stays the one place that says what a stage reads and writes: the commands are DVC's (with its
`${section.key}` interpolation, resolved by DVC's own `dvc.parsing.context.Context`), and a path in a command
is an output when dvc.yaml lists it (or a folder holding one) among the stage's outs, metrics or plots. Why
dvc.yaml is read here and not through `dvc.repo.Repo`: a Repo needs an initialised DVC repository and its
lock, and a sweep only needs the stage definitions (the trials are not tracked by DVC).
"""

from __future__ import annotations

import posixpath
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import ParamsError

_TEMPLATE = re.compile(r"^\$\{\s*([A-Za-z0-9_.\[\]-]+)\s*\}$")


@dataclass(frozen=True)
class StageDef:
    """One stage of dvc.yaml, interpolated: its command's words, inputs, outputs and metrics files."""

    name: str
    argv: tuple[str, ...]
    deps: tuple[str, ...]
    outs: tuple[str, ...]  # outs, metrics and plots
    metrics: tuple[str, ...]
    param_deps: tuple[tuple[str, str], ...]  # (params key, path) for deps written as `${key}` in dvc.yaml


def _entries(items) -> list[str]:
    """dvc.yaml's `outs:`-style list: plain paths or one-key mappings `{path: {options}}`."""
    out = []
    for item in items or []:
        out.append(next(iter(item)) if isinstance(item, dict) else str(item))
    return out


def _norm(path: str) -> str:
    return posixpath.normpath(path.replace("\\", "/"))


def load_stages(repo: Path, base_raw: dict, wanted: list[str]) -> dict[str, StageDef]:
    """The `wanted` stages of `repo`/dvc.yaml (each a `flexid` subcommand), interpolated with `base_raw`, in
    dvc.yaml's order; a stage dvc.yaml does not have is refused, naming those it has."""
    from dvc.parsing.context import Context
    from dvc.utils.serialize import load_yaml

    path = Path(repo) / "dvc.yaml"
    if not path.is_file():
        raise ParamsError(f"{path}: not found (flexid sweep runs the stages dvc.yaml defines; --repo?)")
    raw = load_yaml(path)
    context = Context(base_raw)
    defined = raw.get("stages") or {}
    unknown = [s for s in wanted if s not in defined]
    if unknown:
        raise ParamsError(f"--stages {' '.join(unknown)}: not a stage of {path}; stages: {list(defined)}")
    stages: dict[str, StageDef] = {}
    for name, stage in defined.items():
        cmd = stage.get("cmd")
        if name not in wanted:
            continue
        if not isinstance(cmd, str) or not cmd.strip().startswith("flexid "):
            raise ParamsError(
                f"{path}: stage {name}: its cmd is not one `flexid` command, which a trial runs"
            )
        try:
            argv = tuple(shlex.split(context.resolve_str(cmd)))
            deps_raw = _entries(stage.get("deps"))
            deps = tuple(_norm(context.resolve_str(d)) for d in deps_raw)
            metrics = tuple(_norm(context.resolve_str(m)) for m in _entries(stage.get("metrics")))
            outs = tuple(
                _norm(context.resolve_str(o))
                for o in _entries(stage.get("outs")) + _entries(stage.get("plots"))
            )
        except Exception as error:  # DVC's ResolveError: a ${key} the params do not have
            raise ParamsError(f"{path}: stage {name}: {error}") from None
        param_deps = tuple(
            (m.group(1), resolved)
            for template, resolved in zip(deps_raw, deps, strict=True)
            if (m := _TEMPLATE.match(template.strip()))
        )
        stages[name] = StageDef(name, argv, deps, outs + metrics, metrics, param_deps)
    return stages


def _covers(token: str, paths) -> bool:
    """`token` is one of `paths` or a folder holding one."""
    return any(p == token or p.startswith(token.rstrip("/") + "/") for p in paths)


def _accepts_workers(argv: tuple[str, ...]) -> bool:
    """The stage's command takes --workers (pipeline.commands, the declaration the CLI is built from)."""
    from pipeline import commands

    try:
        return commands.stage(argv[1]).workers is not None
    except KeyError:
        return False


@dataclass(frozen=True)
class TrialStage:
    """One stage of one trial: the arguments after `flexid`, and the params overrides that point a
    `${key}` input at an earlier stage's output in the same trial."""

    name: str
    args: tuple[str, ...]
    overrides: tuple[str, ...]
    metrics: tuple[str, ...]


def plan(stages: dict[str, StageDef], wanted: list[str], folder: Path, params_file: Path) -> list[TrialStage]:
    """The trial's commands for the `wanted` stages, in dvc.yaml's order: outputs under `folder` (the same
    relative paths as in the repository), inputs from the repository unless an earlier wanted stage wrote them
    in this trial, `--params` the trial's own file, `--workers 1` (a trial holds one CPU of the cluster: a
    stage that fanned out into Ray tasks from inside it would wait for CPUs the other trials hold)."""
    unknown = [s for s in wanted if s not in stages]
    if unknown:
        raise ParamsError(
            f"--stages {' '.join(unknown)}: not a flexid stage of dvc.yaml; stages: {list(stages)}"
        )
    produced: set[str] = set()
    out: list[TrialStage] = []
    for name in (s for s in stages if s in wanted):
        stage = stages[name]
        outside = [d for d in stage.deps if d not in produced]
        args: list[str] = []
        for token in stage.argv[1:]:
            norm = _norm(token)
            if token.startswith("-"):
                args.append(token)
            elif norm == "params.yaml":
                args.append(str(params_file))
            elif _covers(norm, stage.outs) or _covers(norm, produced):
                clash = [d for d in outside if _covers(norm, [d]) and not _covers(d, stage.outs)]
                if clash:
                    raise ParamsError(
                        f"stage {name}: `{token}` holds both its outputs and inputs {clash} that this sweep "
                        "does not produce: add the stages that write them to --stages"
                    )
                args.append(str(folder / norm))
            else:
                args.append(token)
        if "--workers" not in args and _accepts_workers(stage.argv):
            args += ["--workers", "1"]
        overrides = tuple(f"{key}='{folder / path}'" for key, path in stage.param_deps if path in produced)
        out.append(TrialStage(name, tuple(args), overrides, stage.metrics))
        produced.update(stage.outs)
    return out
