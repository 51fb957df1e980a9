site_name: loadlift
site_description: Fly PX4 quadrotors that carry loads
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _hooks/
hooks:
  - docs/_hooks/pages.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
validation:
  links:
    anchors: warn
nav:
  - Getting started: index.md
  - Commands: commands.md
  - Missions: missions.md
  - Planning: planning.md
  - Learning: learning.md
  - Several vehicles: consensus.md
  - Fleet frames: fleet-frames.md
  - Physics and controllers: physics.md
  - sim_link: sim-link.md
  - Link protocol: link-protocol.md
  - PX4 in the loop: px4-hil.md
  - Security: security.md
  - Faults and failsafes: faults.md
  - Live telemetry in Rerun: viewer.md
  - Benchmarks: benchmarks.md
  - Results: results/index.md
  - Conventions: conventions.md
  - Development and tests: development.md
  - References: references.md
