# The documentation site: `make docs` builds it into site/ in strict mode (any warning is an error).
site_name: jaxspectral
site_description: Differentiable spectral geometry on triangle meshes, in JAX
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks.py
  griffe_roles.py
use_directory_urls: true
repo_url: null
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.suggest
  palette:
    primary: indigo
  font: false  # no web fonts: the site works offline
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocs-jupyter:
      include: ["notebooks/*.ipynb"]
      execute: true
      allow_errors: false
      include_source: true
      cache: false
      kernel_name: python3
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          inventories: []
          options:
            extensions:
              - docs/griffe_roles.py:SphinxRoles
            docstring_style: numpy
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            members_order: source
            filters: ["!^_", "!^tree_flatten$", "!^tree_unflatten$"]
            heading_level: 2
            merge_init_into_class: true
markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Installation: installation.md
  - Quickstart: quickstart.md
  - Guides:
      - Conventions: conventions.md
      - Choosing an eigensolver: eigensolvers.md
      - Gradients through eigenpairs: gradients.md
      - Functional maps: functional-maps.md
      - Shape optimisation: shape-optimisation.md
      - Real-world inputs: real-world-inputs.md
      - Learning on surfaces: learning.md
  - Notebooks:
      - Descriptors: notebooks/descriptors.ipynb
      - "Functional maps: cat → lion": notebooks/functional_maps.ipynb
      - Shape optimisation: notebooks/shape_optimisation.ipynb
      - Deep functional maps: notebooks/deep_functional_maps.ipynb
  - Command line: cli.md
  - Benchmarks: benchmarks.md
  - API reference:
      - api/index.md
      - Meshes: api/mesh.md
      - Geometry: api/geometry.md
      - Operators: api/operators.md
      - Eigensolvers: api/eigensolvers.md
      - Descriptors: api/descriptors.md
      - Functional maps: api/functional-maps.md
      - Shape optimisation: api/shape-optimisation.md
      - Batches: api/batches.md
      - jaxspectral.shapes: api/shapes.md
      - jaxspectral.datasets: api/datasets.md
      - jaxspectral.plot: api/plot.md
      - jaxspectral.nn: api/nn.md
