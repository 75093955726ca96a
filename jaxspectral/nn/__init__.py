"""jaxspectral.nn: learning on surfaces and point clouds in JAX.

- **DiffusionNet** (Sharp et al. 2022) as equinox modules (:class:`DiffusionNet` and its blocks), with its
  operators from this library (:func:`diffusion_operators`: mass, eigenpairs, tangent frames, vertex gradients;
  computed in float64, used in float32), padding to size buckets (:func:`pad_operators`) and input features
  (:func:`xyz_features`, :func:`hks_features`, :func:`wks_features`).
- **A differentiable functional-map layer** (:class:`FmapLayer`, :func:`fmaps_from_features`): the regularised
  closed form from features (DiffusionNet's Laplacian mask, ULRSSM's resolvent mask), batched, both directions, or
  the library's own fits behind the same call.
- **Losses** (:func:`unsupervised_loss` and its terms, ULRSSM / SURFMNet reference weights) reusing the energy
  terms of :mod:`jaxspectral`'s functional maps.
- **Training and inference**: :func:`train_step` (optax, jitted), :func:`fit` (size buckets, progress,
  checkpoints), :func:`adapt` (test-time adaptation), :func:`deep_match` (a :class:`jaxspectral.MatchResult`).
- **Datasets**: :class:`ShapeDataset` (FAUST_r / SCAPE_r / SHREC'19_r layouts or any folder of meshes or point
  clouds), pairs and splits, and :func:`preprocess`, operators cached on disk keyed by the mesh and the settings,
  in parallel (a local process pool or Dask); ``jaxspectral preprocess DIR --out CACHE``.

Layering: this package sits above the descriptors and functional maps; it imports :mod:`jaxspectral`'s lower
layers, never the CLI or plots.
"""

from ._cache import CacheWarning as CacheWarning
from ._cache import OperatorSettings as OperatorSettings
from ._cache import load_operators as load_operators
from ._cache import mesh_digest as mesh_digest
from ._cache import preprocess as preprocess
from ._cache import spectral_operators as spectral_operators
from ._cache import worker_pool as worker_pool
from ._data import GroundTruthMap as GroundTruthMap
from ._data import ShapeDataset as ShapeDataset
from ._data import ShapeRecord as ShapeRecord
from ._data import make_pairs as make_pairs
from ._data import read_correspondence as read_correspondence
from ._diffusionnet import DiffusionNet as DiffusionNet
from ._diffusionnet import DiffusionNetBlock as DiffusionNetBlock
from ._diffusionnet import LearnedTimeDiffusion as LearnedTimeDiffusion
from ._diffusionnet import MiniMLP as MiniMLP
from ._diffusionnet import SpatialGradientFeatures as SpatialGradientFeatures
from ._diffusionnet import project_diffusion_times as project_diffusion_times
from ._fmap_layer import FmapLayer as FmapLayer
from ._fmap_layer import SpectralBasis as SpectralBasis
from ._fmap_layer import fmap_mask as fmap_mask
from ._fmap_layer import fmaps_from_features as fmaps_from_features
from ._fmap_layer import project_features as project_features
from ._fmap_layer import regularized_fmap as regularized_fmap
from ._inputs import hks_features as hks_features
from ._inputs import random_rotation as random_rotation
from ._inputs import wks_features as wks_features
from ._inputs import xyz_features as xyz_features
from ._losses import SURFMNET_WEIGHTS as SURFMNET_WEIGHTS
from ._losses import ULRSSM_WEIGHTS as ULRSSM_WEIGHTS
from ._losses import bijectivity_loss as bijectivity_loss
from ._losses import coupling_loss as coupling_loss
from ._losses import descriptor_commutativity_loss as descriptor_commutativity_loss
from ._losses import descriptor_preservation_loss as descriptor_preservation_loss
from ._losses import fmap_supervision_loss as fmap_supervision_loss
from ._losses import ground_truth_fmap as ground_truth_fmap
from ._losses import laplacian_commutativity_loss as laplacian_commutativity_loss
from ._losses import orthonormality_loss as orthonormality_loss
from ._losses import soft_correspondence as soft_correspondence
from ._losses import soft_geodesic_loss as soft_geodesic_loss
from ._losses import unsupervised_loss as unsupervised_loss
from ._operators import DiffusionOperators as DiffusionOperators
from ._operators import diffusion_operators as diffusion_operators
from ._operators import pad_operators as pad_operators
from ._train import Sample as Sample
from ._train import TrainResult as TrainResult
from ._train import adapt as adapt
from ._train import bucket_size as bucket_size
from ._train import deep_match as deep_match
from ._train import fit as fit
from ._train import load_checkpoint as load_checkpoint
from ._train import make_optimizer as make_optimizer
from ._train import pad_sample as pad_sample
from ._train import pair_loss as pair_loss
from ._train import save_checkpoint as save_checkpoint
from ._train import train_step as train_step

__all__ = [
    "DiffusionOperators", "diffusion_operators", "pad_operators", "hks_features", "random_rotation", "wks_features",
    "xyz_features", "DiffusionNet", "DiffusionNetBlock", "LearnedTimeDiffusion", "MiniMLP",
    "SpatialGradientFeatures", "project_diffusion_times", "FmapLayer", "SpectralBasis", "fmap_mask",
    "fmaps_from_features", "project_features", "regularized_fmap", "SURFMNET_WEIGHTS", "ULRSSM_WEIGHTS",
    "bijectivity_loss", "coupling_loss", "descriptor_commutativity_loss", "descriptor_preservation_loss",
    "fmap_supervision_loss", "ground_truth_fmap", "laplacian_commutativity_loss", "orthonormality_loss",
    "soft_correspondence", "soft_geodesic_loss", "unsupervised_loss", "Sample", "TrainResult", "adapt",
    "bucket_size", "deep_match", "fit", "load_checkpoint", "make_optimizer", "pad_sample", "pair_loss",
    "save_checkpoint", "train_step", "GroundTruthMap", "ShapeDataset", "ShapeRecord", "make_pairs",
    "read_correspondence", "CacheWarning", "OperatorSettings", "load_operators", "mesh_digest", "preprocess",
    "spectral_operators", "worker_pool",
]
