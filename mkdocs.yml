# The manual: `make docs` builds it into site/ (strict: a broken link or reference fails).
site_name: crowdexp
site_description: Batched crowd simulator and shared-parameter PPO for studying reinforcement-learned crowds
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    primary: indigo
hooks:
  - docs/hooks/reference.py  # writes reference/config.md and reference/commands.md from the code
exclude_docs: |
  hooks/
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            heading_level: 2
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Usage: usage.md
  - Configuration: configuration.md
  - From Python: python.md
  - Experiments and campaigns: experiments.md
  - The sweep: sweep.md
  - Running on a cluster: cluster.md
  - Results: results.md
  - Baselines: baselines.md
  - Validation: validation.md
  - Reliability: reliability.md
  - Performance: performance.md
  - Extending: extending.md
  - Architecture: architecture.md
  - Physics: physics.md
  - Reference:
      - Configuration reference: reference/config.md
      - Command reference: reference/commands.md
      - Python API: reference/api.md
