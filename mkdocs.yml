site_name: workbench
site_description: Offline analysis workbench for object-based SLAM under pose ambiguity (MHPE + max-mixture iSAM2)
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Datasets: datasets.md
  - Front ends: frontends.md
  - Back ends: backends.md
  - The shipped models and training: models.md
  - The recording and the viewer: recording.md
  - Analysing a run: analysis.md
  - Whole datasets on Ray: batch.md
  - From Python: python.md
  - Extending: extending.md
  - Bad input: bad-input.md
  - Conventions and layout: conventions.md
  - Benchmarks: benchmarks.md
  - API reference: reference.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            docstring_style: sphinx
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
