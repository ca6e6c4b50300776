"""The typed schema of params.yaml, one module per section.

Every stage loads its parameters through `load_params`, which refuses an unknown key, a wrong type or an
out-of-range value with the key path (e.g. ``rig.links.0.radius_m``) before any work is done.
Units are in the names (``_m``, ``_s``, ``_hz``, ``_nm_per_rad``) and everything is SI.

Where things are: the rules every section follows (strictness, units, cost bounds) in `base`; one module per
section of params.yaml, named after it (`rig`, `simulate`, `ingest`, `align`, `fit`, `evaluate`, `real`, `teleop`,
`fit_delay`, `export`, `finetune`); the whole file (`Params`) and the rules that span sections in `schema`;
reading a file (YAML 1.2, overlays, error messages) in `load`. Everything is importable from here,
`from pipeline.params import FitParams`, as it was when the schema was one module.
"""

from pipeline.params.align import AlignParams, LeadSweepParams
from pipeline.params.base import MAX_LM_WEIGHTS, N_JOINTS, Strict
from pipeline.params.evaluate import EvaluateParams
from pipeline.params.export import (
    ExportClosedLoopParams,
    ExportDQNParams,
    ExportParams,
    ExportToleranceParams,
)
from pipeline.params.finetune import FinetuneParams
from pipeline.params.fit import (
    DERIVED_OPS,
    SEED_LM,
    SEED_NETWORK,
    AnchorParams,
    DerivativeFilterParams,
    DerivedParams,
    FitParams,
    FreeRunParams,
    LMParams,
    ModelSpecParams,
    NetworkParams,
    RigKinematicsParams,
    SearchParams,
    SignalParams,
)
from pipeline.params.fit_delay import FitDelayParams
from pipeline.params.ingest import (
    EPISODE_PLACEHOLDER,
    SOURCE_FORMATS,
    BridgeParams,
    EncoderParams,
    IngestParams,
    SourceFormat,
    StreamSpec,
)
from pipeline.params.load import (
    MAX_PARAMS_BYTES,
    MAX_YAML_NODES,
    OVERLAY_KEY,
    load_params,
    load_raw,
    merge_overlay,
    parse_params,
    read_yaml,
)
from pipeline.params.real import RealParams
from pipeline.params.rig import JointParams, LinkParams, RigGeometryParams, RigParams, SimRigParams
from pipeline.params.schema import SEED_TABLE1_OVERRIDES, Params, effective_rig
from pipeline.params.simulate import CircleParams, ExcitationParams, SensorParams, SimulateParams
from pipeline.params.teleop import Regime, SyntheticRegime, TeleopParams, TeleopTask, TraceName

__all__ = [
    "DERIVED_OPS",
    "EPISODE_PLACEHOLDER",
    "MAX_LM_WEIGHTS",
    "MAX_PARAMS_BYTES",
    "MAX_YAML_NODES",
    "N_JOINTS",
    "OVERLAY_KEY",
    "SEED_LM",
    "SEED_NETWORK",
    "SEED_TABLE1_OVERRIDES",
    "SOURCE_FORMATS",
    "AlignParams",
    "AnchorParams",
    "BridgeParams",
    "CircleParams",
    "DerivativeFilterParams",
    "DerivedParams",
    "EncoderParams",
    "EvaluateParams",
    "ExcitationParams",
    "ExportClosedLoopParams",
    "ExportDQNParams",
    "ExportParams",
    "ExportToleranceParams",
    "FinetuneParams",
    "FitDelayParams",
    "FitParams",
    "FreeRunParams",
    "IngestParams",
    "JointParams",
    "LMParams",
    "LeadSweepParams",
    "LinkParams",
    "ModelSpecParams",
    "NetworkParams",
    "Params",
    "RealParams",
    "Regime",
    "RigGeometryParams",
    "RigKinematicsParams",
    "RigParams",
    "SearchParams",
    "SensorParams",
    "SignalParams",
    "SimRigParams",
    "SimulateParams",
    "SourceFormat",
    "StreamSpec",
    "Strict",
    "SyntheticRegime",
    "TeleopParams",
    "TeleopTask",
    "TraceName",
    "effective_rig",
    "load_params",
    "load_raw",
    "merge_overlay",
    "parse_params",
    "read_yaml",
]
