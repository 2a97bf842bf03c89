site_name: afmjax
site_description: A JAX differentiable simulator of tapping-mode and bimodal AFM that tunes the Z-feedback loop
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Model and validation: model.md
  - Feedback loop and images: loop.md
  - Tuning: tuning.md
  - Self-retuning gains: adaptive.md
  - Noise and dissipation: noise.md
  - Nonlinear dynamics: dynamics.md
  - Fitting APD curves: fit.md
  - Notebooks and the dissertation: notebooks.md
  - Command line: cli.md
  - Python API: api.md
  - Benchmarks: benchmarks.md
  - Design note: design.md
exclude_docs: |
  _generated/
  hooks/
hooks:
  - docs/hooks/cli_reference.py
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [docs]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            heading_level: 3
            members_order: source
            show_signature_annotations: true
            separate_signature: true
