site_name: potmap
site_description: Probabilistic occupancy maps from 2-D LIDAR
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

nav:
  - Getting started: index.md
  - Command line: cli.md
  - Python API: api.md
  - File formats: formats.md
  - ROS: ros.md
  - Protocols: protocols.md
  - Table of record: results.md
  - Transfer (POT, RePOT): transport.md
  - ABHM: abhm.md
  - City scale: scale.md
  - Defaults: defaults.md
  - Architecture: architecture.md

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            heading_level: 3
            merge_init_into_class: true
            show_if_no_docstring: false

exclude_docs: |
  figures/*.json

validation:
  links:
    absolute_links: relative_to_docs
