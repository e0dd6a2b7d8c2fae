# The documentation site: `make docs` builds it into site/ (ignored), tests/test_docs.py builds it
# strictly and screenshots two pages. Pages that must come from the code (one per env id, the
# tutorials, the leaderboard, pictures) are made at build time by docs/hooks/site.py.
site_name: ca_env
site_description: Decentralized control of self-reconfigurable lattice robots, after Butler, Kotay, Rus and Tomita
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  /hooks/
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
  palette:
    primary: indigo

hooks:
  - docs/hooks/site.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_if_no_docstring: false

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The model: model/index.md
  - Rule language: rulelang.md
  - Environments: envs/index.md          # one page per registered id: filled in by the hook
  - Benchmark: benchmark/index.md
  - Verifier: verifier/index.md
  - Tutorials: tutorials/index.md        # one page per script of tutorials/: filled in by the hook
  - API reference:
      - api/index.md
      - api/core.md
      - api/rulelang.md
      - api/policies.md
      - api/envs.md
      - api/bench.md
      - api/verify.md
  - Notes:
      - ARCHITECTURE.md
      - verification.md
      - runtime.md
      - search.md
      - speed.md
      - torchrl.md
