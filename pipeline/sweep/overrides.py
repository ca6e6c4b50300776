"""Parameter overrides given as DVC gives them (`-S key=value`, `-S key=v1,v2`, `choice(...)`, `range(...)`), for
`flexid sweep run`.

Why DVC's own functions and not a parser of ours: `dvc exp run -S` reads these strings with Hydra's override
grammar (`dvc.utils.hydra`), and a Tune sweep must mean by `-S fit.lm.epochs=5,10` exactly what `dvc exp run
--queue -S fit.lm.epochs=5,10` means: the same grid (the cartesian product over the swept keys), the same
values (Hydra's typing: `5` an int, `false` a bool, `[0,5]` a list), the same refusal of an unknown key (DVC
applies them to a struct config), and the same key syntax for a list of mappings: `fit.models.0.input_taps`
(DVC 3.67.1 refuses `fit.models[0].input_taps` with a Hydra lexer error). What flexid adds is its own schema
check of every trial's parameter file before any trial runs, and messages that name the key.
"""

from __future__ import annotations

import re
from pathlib import Path

from pipeline.errors import ParamsError
from pipeline.params import Params, load_raw, parse_params
from pipeline.params.load import valid_keys

PARAMS_NAME = "params.yaml"  # each trial's own parameter file, named as the stage commands read it

_BRACKET = re.compile(r"\[(\d+)\]")


def _hint(override: str) -> str:
    if _BRACKET.search(override.split("=", 1)[0]):
        fixed = _BRACKET.sub(r".\1", override.split("=", 1)[0]).lstrip(".")
        return f" (a list item is `{fixed}`, not `[N]`: DVC's -S syntax)"
    return ""


def _parse_error(overrides: list[str], error: BaseException) -> ParamsError:
    """Which override Hydra could not read: each is parsed alone, so the message names the bad one."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    for override in overrides:
        try:
            parser.parse_overrides([override])
        except Exception as one:  # OverrideParseException: its first line says where the lexer stopped
            first = str(one).splitlines()[0]
            return ParamsError(f"-S {override!r}: not a DVC/Hydra override: {first}{_hint(override)}")
    return ParamsError(f"-S {' '.join(overrides)}: not DVC/Hydra overrides: {error}")


def expand(sets: list[str]) -> list[list[str]]:
    """The trials of `-S` values, as DVC queues them: one list of `key=value` overrides per trial, the
    cartesian product over every swept key (`a=1,2 b=x,y`: four trials), in DVC's order."""
    from dvc.utils.hydra import get_hydra_sweeps

    if not sets:
        raise ParamsError("no -S overrides: a sweep needs at least one `-S key=value[,value...]`")
    try:
        sweeps = get_hydra_sweeps({PARAMS_NAME: list(sets)})
    except Exception as error:  # OverrideParseException, DVC's InvalidArgumentError (glob choice)
        raise _parse_error(list(sets), error) from None
    return [list(sweep[PARAMS_NAME]) for sweep in sweeps]


def _composition_error(base: Path, overrides: list[str], error: BaseException) -> ParamsError:
    cause = error.__cause__ or error
    text = str(cause)
    unknown = re.search(r"Could not override '([^']+)'", text)
    if unknown:
        key = unknown.group(1)
        parent = tuple(int(p) if p.isdigit() else p for p in key.split(".")[:-1])
        keys = valid_keys(parent)
        return ParamsError(
            f"-S {key}=...: unknown key {key!r}: {base} has no such parameter (check its spelling and "
            "section; a list item is `section.list.N.key`)"
            + (f"; valid keys here: {', '.join(keys)}" if keys else "")
        )
    missing = re.search(r"Could not (?:delete|append to) (?:from config\. )?'?([^'\s]+)", text)
    if missing:
        return ParamsError(f"-S: {missing.group(0)} ({base})")
    return ParamsError(f"-S {' '.join(overrides)}: {text.splitlines()[0]}{_hint(' '.join(overrides))}")


def write_trial_params(base: Path, overrides: list[str], path: Path, label: str = "") -> Params:
    """`base` (an overlay merged) with `overrides` applied the way `dvc exp run -S` applies them, written to
    `path` and validated by flexid's schema: a ParamsError names `label` (the trial and its overrides) and
    the key, before any trial runs."""
    from dvc.utils.hydra import apply_overrides
    from dvc.utils.serialize import dump_yaml

    raw = load_raw(base)
    path.parent.mkdir(parents=True, exist_ok=True)
    # dvc's YAML (ruamel, YAML 1.2): the writer DVC itself uses when it rewrites params.yaml for -S
    dump_yaml(path, raw)
    try:
        apply_overrides(path, list(overrides))
    except Exception as error:  # dvc's InvalidArgumentError from Hydra's composition or parse errors
        raise _composition_error(base, list(overrides), error) from None
    return parse_params(load_raw(path), label or str(path))
