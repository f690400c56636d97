site_name: dsmop-torchrl
site_description: TorchRL components for DSMOP-Drive, safe multi-objective deep RL for autonomous driving
docs_dir: docs
strict: true
exclude_docs: |
  griffe_docstrings.py
  mkdocs_hooks.py

theme:
  name: material
  font: false            # the system fonts: nothing fetched from a font CDN, at build or read time
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
  palette:
    scheme: default

validation:
  links:
    anchors: warn        # a link to a missing heading fails --strict too

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
      # GitHub's heading ids, so that the docs' #anchors work on GitHub and on the site alike
      slugify: !!python/object/apply:pymdownx.slugs.slugify
        kwds:
          case: lower
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: ["."]   # the repository root: snippets may include README.md and docs/tutorials/*.py
      check_paths: true  # a missing snippet fails the build

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [".", "docs/tutorials"]
          options:
            docstring_style: google
            docstring_options:
              # the types live in the signatures; a few arguments (actors, Q networks) are duck-typed there
              warn_missing_types: false
            extensions:
              - docs/griffe_docstrings.py:ProjectDocstrings
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            # private names stay out, except the losses' _AcceptedKeys: the TorchRL keys each accepts
            filters: ["!^_[^_]", "^_AcceptedKeys$"]
            inherited_members: ["_AcceptedKeys"]  # NCRPGUpdater's keys are its trust-region base's

hooks:
  - docs/mkdocs_hooks.py

nav:
  - Home: index.md
  - Getting started: getting_started.md
  - Tutorials:
      - A plain loop on the merge ramp: tutorials/merge_ramp_loop.md
      - Any env: tutorials/any_env.md
      - TorchRL's Trainer and hooks: tutorials/trainer_hooks.md
  - Components:
      - Environment: environment.md
      - Transforms: components/transforms.md
      - Losses: components/losses.md
      - Policy updaters: components/updaters.md
      - Constraint hook: components/hook.md
      - Agents: components/agents.md
  - Recipes & configuration: recipes.md
  - Results:
      - Results: results.md
      - Claims ledger: reproduction.md
      - Protocol: protocol.md
  - Performance: performance.md
  - Distributed: distributed.md
  - W&B: wandb.md
  - Baselines: baselines.md
  - Method map: method_map.md
  - Architecture: architecture.md
  - Notebook:
      - notebook/README.md
      - v1: notebook/v1.md
      - v0: notebook/v0.md
      - Performance: notebook/performance.md
  - API reference:
      - Environments: api/envs.md
      - Transforms: api/transforms.md
      - Objectives: api/objectives.md
      - Hooks: api/hooks.md
      - Networks: api/modules.md
      - Agents: api/agents.md
      - Evaluation: api/eval.md
