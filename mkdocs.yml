site_name: hsvjax
site_description: A differentiable JAX simulator of a flexible air-breathing hypersonic vehicle
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  /_hooks/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.highlight

hooks:
  - docs/_hooks/benchmark_tables.py

watch:
  - hsvjax
  - CHANGELOG.md
  - benchmarks/README.md

markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: [!relative $config_dir]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/_hooks/griffe_hsvjax.py:HsvjaxConventions
            docstring_style: google
            docstring_options:
              # the docstrings give no types (the signatures carry them, or none)
              warn_missing_types: false
            show_source: false
            show_root_heading: false
            show_submodules: false
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false
            heading_level: 2

nav:
  - Home: index.md
  - The model: model.md
  - Paper reproductions:
      - papers.md
      - Parker et al. 2007: papers/parker2007.md
      - The robustness thesis: papers/robustness_thesis.md
      - Sun et al.: papers/sun.md
      - Wilcox et al. 2010: papers/wilcox2010.md
      - Hou et al. 2015: papers/hou2015.md
  - Gain tuning: tuning.md
  - Command line: cli.md
  - Frequency analysis: frequency.md
  - Uncertainty: uncertainty.md
  - Sweeps on several machines: cluster.md
  - Bad input: bad_input.md
  - References: references.md
  - Performance: performance.md
  - Changelog: changelog.md
  - API reference:
      - api/index.md
      - hsvjax: api/hsvjax.md
      - hsvjax.controllers: api/controllers.md
      - hsvjax.tuning: api/tuning.md
      - hsvjax.scenarios: api/scenarios.md
      - hsvjax.references: api/references.md
      - hsvjax.uncertainty: api/uncertainty.md
      - hsvjax.stats: api/stats.md
      - hsvjax.studies: api/studies.md
      - hsvjax.thermoelastic: api/thermoelastic.md
      - hsvjax.plotting: api/plotting.md
      - hsvjax.atmosphere: api/atmosphere.md
      - hsvjax.presets: api/presets.md
