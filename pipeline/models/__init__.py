"""Network definitions, preprocessing and the shipped weights of the CCA detector and segmenter."""

from pipeline.models.nets import DetectorNet, UNet
from pipeline.models.weights import default_path, load_weights, save_weights

__all__ = ["DetectorNet", "UNet", "default_path", "load_weights", "save_weights"]
