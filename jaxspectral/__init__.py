"""jaxspectral: differentiable spectral geometry on triangle meshes, in JAX."""

from . import shapes as shapes
from ._eigsh import DENSE_MAX_N as DENSE_MAX_N
from ._eigsh import EigshInfo as EigshInfo
from ._eigsh import default_shift as default_shift
from ._eigsh import eigsh as eigsh
from ._eigsh import relative_residuals as relative_residuals
from ._eigsh import spectrum as spectrum
from ._eigvjp import attach_vjp as attach_vjp
from ._errors import MeshError as MeshError
from ._errors import MeshWarning as MeshWarning
from ._geometry import cotangents_from_squared_lengths as cotangents_from_squared_lengths
from ._geometry import face_areas as face_areas
from ._geometry import face_areas_from_squared_lengths as face_areas_from_squared_lengths
from ._geometry import face_normals as face_normals
from ._geometry import squared_edge_lengths as squared_edge_lengths
from ._geometry import vertex_normals as vertex_normals
from ._io import from_trimesh as from_trimesh
from ._io import load_mesh as load_mesh
from ._io import save_mesh as save_mesh
from ._io import to_trimesh as to_trimesh
from ._mesh import Mesh as Mesh
from ._operators import cotangent_weights as cotangent_weights
from ._operators import edge_pattern as edge_pattern
from ._operators import face_gradient as face_gradient
from ._operators import graph_laplacian as graph_laplacian
from ._operators import laplacian as laplacian
from ._operators import mass_from_squared_lengths as mass_from_squared_lengths
from ._operators import mass_matrix as mass_matrix
from ._operators import stiffness_from_squared_lengths as stiffness_from_squared_lengths
from ._operators import stiffness_matrix as stiffness_matrix
from ._operators import vertex_divergence as vertex_divergence
from ._sparse import SparsityPattern as SparsityPattern
from ._sparse import SymmetricSparse as SymmetricSparse
from ._topology import Topology as Topology

__version__ = "0.1.0"
