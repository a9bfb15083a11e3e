"""Models of the LaksNet paper, their preprocessing, training and evaluation.

Importing the package imports every architecture module, which registers its models
(models.registry: create_model, list_models, get_preprocess).
"""
from models.preprocess import PreprocessSpec, decode_jpeg, crop_resize, to_input_tensor  # noqa: F401
from models.registry import create_model, list_models, get_preprocess, register_model  # noqa: F401
from models import laksnet, nvidia, ablations, backbones  # noqa: F401,E402  (they register themselves)
