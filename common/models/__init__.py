"""Neural networks of DRL-DisasterVC(3D): the attentive 3D CNN, MHRA and the pixel-control head."""

from disastervc.common.models.mhra import MHRA
from disastervc.common.models.network import DisasterVCNet, ModelOutput, build_model
from disastervc.common.models.pixel_control import PixelControlHead

__all__ = ["MHRA", "DisasterVCNet", "ModelOutput", "PixelControlHead", "build_model"]
