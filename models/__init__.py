"""Models of the LaksNet paper, their preprocessing, training and evaluation."""
from models.preprocess import PreprocessSpec, decode_jpeg, crop_resize, to_input_tensor  # noqa: F401
from models.registry import create_model, list_models, get_preprocess, register_model  # noqa: F401
