"""Terrain images, visual encoders (DINO ViT in Flax and a weight-free default) and feature-image tiling.

The map's geometry and the features under the vehicle belong to the worlds (`envs.terrain`).

`eq:rgb_vfm`: an encoder maps an RGB image (h, w, 3) to a feature image (h // xi, w // xi, xi_f).
"""
from magic_jax.vision.contract import Encoder, check_images, feature_image_shape
from magic_jax.vision.default_encoder import TextureEncoder, texture_features
from magic_jax.vision.dino_weights import (
    find_dino_weights,
    load_dino_encoder,
    load_dino_params,
    read_state_dict,
    state_dict_to_params,
    validate_state_dict,
)
from magic_jax.vision.encoders import DEFAULT_ENCODER, ENCODER_NAMES, default_encoder, load_encoder, make_encoder
from magic_jax.vision.feature_map import MAP_SHAPE, build_feature_map, project_feature_map, tile_feature_image
from magic_jax.vision.terrain_images import (
    GENERATOR_NAMES,
    TERRAIN_NAMES,
    generate_terrain,
    is_image_file,
    load_terrain_image,
    terrain_image,
)
from magic_jax.vision.vit import VIT_CONFIGS, ViTConfig, ViTEncoder, random_vit_encoder

__all__ = [
    "DEFAULT_ENCODER", "ENCODER_NAMES", "Encoder", "GENERATOR_NAMES", "MAP_SHAPE", "TERRAIN_NAMES", "TextureEncoder",
    "VIT_CONFIGS", "ViTConfig", "ViTEncoder", "build_feature_map", "check_images", "default_encoder",
    "feature_image_shape", "find_dino_weights", "generate_terrain", "is_image_file", "load_dino_encoder",
    "load_dino_params", "load_encoder", "load_terrain_image", "make_encoder", "project_feature_map",
    "random_vit_encoder", "read_state_dict", "state_dict_to_params", "terrain_image", "texture_features",
    "tile_feature_image", "validate_state_dict",
]
