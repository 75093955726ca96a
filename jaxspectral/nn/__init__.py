"""jaxspectral.nn: learned features on surfaces and point clouds (equinox modules), functional-map layers, losses,
training and datasets with cached operators.

Layering: this package sits above the descriptors and functional maps (it imports ``jaxspectral``'s lower layers,
never the CLI or plots).
"""
