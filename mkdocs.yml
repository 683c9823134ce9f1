site_name: flatness
site_description: >-
  Offline reinforcement learning and a learned MPC for flatness control of cold rolling
  mills: the manual.
docs_dir: docs
site_dir: site

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Your mill's data: data.md
      - Configuration: configuration.md
      - Training: training.md
      - Evaluation: evaluation.md
      - Export and deployment: export.md
      - Reliability: reliability.md
  - Design:
      - The simulated mill: simulator.md
      - A family of mills: mills.md
      - Algorithms: algorithms.md
      - Architecture: architecture.md
  - Results:
      - Results: results.md
      - Earlier measurements: results-archive.md
      - Benchmarks: benchmarks.md
  - API reference: reference.md

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.inlinehilite

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            heading_level: 3
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_bases: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true

# Strict builds (mkdocs build --strict) fail on any of these.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
