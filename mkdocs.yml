site_name: aflc-gym
site_description: Batched PyTorch musculotendon models (Millard 2012, AFLC 1 and 2) behind Gymnasium environments
docs_dir: docs
strict: true
# The result files' tables are parts of pages (docs/generate.py), not pages.
exclude_docs: |
  results/*/tables/
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: false
            members_order: source
nav:
  - Getting started: index.md
  - Models: models.md
  - Speed: speed.md
  - The paper's benchmark: benchmark.md
  - Against real muscle: validation.md
  - Environments: environments.md
  - Agents: agents.md
  - API reference: api.md
  - FAQ: faq.md
