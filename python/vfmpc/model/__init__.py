"""The CDNA video prediction model: network (``cdna``), checkpoints (``checkpoint``), the
planning interface (``predictor``), training (``train``, ``vfmpc train``) and evaluation
(``evaluate``, ``vfmpc model-eval``)."""
from vfmpc.model.cdna import CDNA, CDNAConfig, apply_cdna, apply_dna
from vfmpc.model.checkpoint import CheckpointError, load_model, save_weights
from vfmpc.model.predictor import FlowPrediction, VideoPredictor, load_predictor

__all__ = [
    "CDNA",
    "CDNAConfig",
    "CheckpointError",
    "FlowPrediction",
    "VideoPredictor",
    "apply_cdna",
    "apply_dna",
    "load_model",
    "load_predictor",
    "save_weights",
]
