"""RegNet's network (:mod:`.nin`) and its LightningModule (:mod:`.regnet`)."""

from regnet_pl.models.nin import NiNBlock, RegNetNetwork, check_input_size, feature_size, min_input_size
from regnet_pl.models.regnet import RegNet, euclidean_loss

__all__ = [
    "NiNBlock",
    "RegNet",
    "RegNetNetwork",
    "check_input_size",
    "euclidean_loss",
    "feature_size",
    "min_input_size",
]
