"""jaxspectral: differentiable spectral geometry on triangle meshes, in JAX."""

from . import shapes as shapes
from ._errors import MeshError as MeshError, MeshWarning as MeshWarning
from ._geometry import (
    cotangents_from_squared_lengths as cotangents_from_squared_lengths,
    face_areas as face_areas,
    face_areas_from_squared_lengths as face_areas_from_squared_lengths,
    face_normals as face_normals,
    squared_edge_lengths as squared_edge_lengths,
    vertex_normals as vertex_normals,
)
from ._io import (
    from_trimesh as from_trimesh,
    load_mesh as load_mesh,
    save_mesh as save_mesh,
    to_trimesh as to_trimesh,
)
from ._mesh import Mesh as Mesh
from ._operators import (
    cotangent_weights as cotangent_weights,
    edge_pattern as edge_pattern,
    face_gradient as face_gradient,
    graph_laplacian as graph_laplacian,
    laplacian as laplacian,
    mass_from_squared_lengths as mass_from_squared_lengths,
    mass_matrix as mass_matrix,
    stiffness_from_squared_lengths as stiffness_from_squared_lengths,
    stiffness_matrix as stiffness_matrix,
    vertex_divergence as vertex_divergence,
)
from ._sparse import SparsityPattern as SparsityPattern, SymmetricSparse as SymmetricSparse
from ._topology import Topology as Topology

__version__ = "0.1.0"
