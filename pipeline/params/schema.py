"""The whole of params.yaml: one optional section per stage, the rules that span sections, and the rig the
simulation builds from two of them (`effective_rig`)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

from pipeline.errors import ParamsError
from pipeline.params.align import AlignParams
from pipeline.params.base import Strict
from pipeline.params.evaluate import EvaluateParams
from pipeline.params.export import ExportParams
from pipeline.params.finetune import FinetuneParams
from pipeline.params.fit import KINEMATIC_OPS, FitParams, RigKinematicsParams
from pipeline.params.fit_delay import FitDelayParams
from pipeline.params.ingest import IngestParams, LimitsParams
from pipeline.params.real import RealParams
from pipeline.params.rig import RigGeometryParams, RigParams
from pipeline.params.simulate import SimulateParams
from pipeline.params.teleop import TeleopParams


class Params(Strict):
    seed: Annotated[int, Field(ge=0, le=2**32 - 1)] = 0  # numpy and torch take 32-bit seeds
    rig: RigGeometryParams | None = None  # the arm's geometry: read by simulate and align
    simulate: SimulateParams | None = None  # the simulated rig (a real rig has none)
    ingest: IngestParams | None = None
    align: AlignParams | None = None
    fit: FitParams | None = None
    evaluate: EvaluateParams | None = None
    real: RealParams | None = None
    teleop: TeleopParams | None = None
    fit_delay: FitDelayParams | None = None
    export: ExportParams | None = None
    finetune: FinetuneParams | None = None

    @model_validator(mode="after")
    def _test_traces_for_finetune(self) -> Params:
        trace = self.finetune is not None and "trace" in self.finetune.regimes
        if trace and (self.fit_delay is None or not self.fit_delay.test_traces):
            raise ValueError("finetune's trace regime replays fit_delay.test_traces: give at least one")
        return self

    @model_validator(mode="after")
    def _rig_for_kinematic_features(self) -> Params:
        """A kinematic feature (fit.models[*].derived[*] forward/inverse_kinematics) without its own `rig`
        takes the geometry of params.yaml's `rig` section: the kinematics align and export already use."""
        if self.fit is None:
            return self
        models, changed = [], False
        for i, model in enumerate(self.fit.models):
            derived = []
            for j, d in enumerate(model.derived):
                if d.op in KINEMATIC_OPS and d.rig is None:
                    if self.rig is None:
                        raise ValueError(
                            f"fit.models.{i}.derived.{j} ({d.name!r}): {d.op} needs the rig section "
                            "(shoulder_height_m, links) or its own `rig` (link_lengths_m, shoulder_height_m)"
                        )
                    geometry = RigKinematicsParams(
                        link_lengths_m=[link.length_m for link in self.rig.links],
                        shoulder_height_m=self.rig.shoulder_height_m,
                    )
                    d, changed = d.model_copy(update={"rig": geometry}), True
                derived.append(d)
            models.append(model.model_copy(update={"derived": derived}))
        if not changed:
            return self
        return self.model_copy(update={"fit": self.fit.model_copy(update={"models": models})})

    @model_validator(mode="after")
    def _rig_for_plausibility(self) -> Params:
        """Ingest's physical bounds (ingest.limits) left out take the rig's: its joints' limits by name and
        its reach (the links end to end), so the rig described once bounds what is recorded on it."""
        if self.ingest is None or self.ingest.limits is not None or self.rig is None:
            return self
        ingest = self.ingest.model_copy()
        ingest._rig_limits = LimitsParams(joints=self.rig.joint_limits, reach_m=self.rig.reach_m)
        return self.model_copy(update={"ingest": ingest})

    @model_validator(mode="after")
    def _rig_for_simulate(self) -> Params:
        if self.simulate is not None and self.rig is None:
            raise ValueError("simulate needs the rig section (the arm's geometry: shoulder_height_m, links)")
        return self


# The seed's Table 1 as printed. Applied by rig_preset: seed_table1; the rig then collapses under gravity.
SEED_TABLE1_OVERRIDES = {
    "link_radius_m": [0.0005, 0.004],
    "drive_stiffness_nm_per_rad": [23.0, 1.6e-4, 0.71e-4],
}


def effective_rig(params: Params) -> RigParams:
    """The rig the simulation builds: the geometry (`rig`) with the simulated loads and drives
    (`simulate.rig`), or with the seed's Table 1 values put over them (`simulate.rig_preset`)."""
    if params.simulate is None or params.rig is None:
        raise ParamsError("params: the simulated rig needs the rig and simulate sections")
    sim = params.simulate
    rig = RigParams(
        shoulder_height_m=params.rig.shoulder_height_m,
        gravity_m_s2=sim.rig.gravity_m_s2,
        tip_mass_kg=sim.rig.tip_mass_kg,
        links=params.rig.links,
        joints=sim.rig.joints,
    )
    if sim.rig_preset == "sane":
        return rig
    links = [
        link.model_copy(update={"radius_m": radius})
        for link, radius in zip(rig.links, SEED_TABLE1_OVERRIDES["link_radius_m"], strict=True)
    ]
    joints = rig.joints.model_copy(
        update={"drive_stiffness_nm_per_rad": SEED_TABLE1_OVERRIDES["drive_stiffness_nm_per_rad"]}
    )
    return rig.model_copy(update={"links": links, "joints": joints})
