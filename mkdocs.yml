site_name: rnrdp
site_description: Responsive Noise-Relaying Diffusion Policy, served
# No site_url: the site is built to be read from disk or any host path.
docs_dir: docs
# docs/hooks.py expands the reference pages' module lists; it is not a page of the site
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
strict: true
theme:
  name: material
  # false: no font download from Google at build or view time; the system fonts are used
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
# Every link check is an error under --strict: a moved page must not leave a dead link.
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      # the README's "Your own robot" loop is included, not copied: one source, one test
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [".", "server", "client", "sim_clients"]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
nav:
  - Home: index.md
  - Concepts: concepts.md
  - Serve: serve.md
  - Real time and delay: realtime.md
  - Client: client.md
  - Train: train.md
  - Simulators: simulators.md
  - Cameras and visual policies: visual.md
  - API: api.md
  - Deploy and security: deploy.md
  - Benchmarks: benchmarks.md
  - Results:
      - results/index.md
      - "The paper's tables (regenerated)": paper-tables.md
      - "2026-12-14 Demos a policy can learn": results/2026-12-14-learnable-demos.md
      - "2026-12-14 Relocate ablations": results/2026-12-14-relocate-ablations.md
      - "2026-12-15 The Relocate study": results/2026-12-15-relocate-study.md
      - "2026-12-15 Why the RNR-DP settings differ": results/2026-12-15-rnrdp-settings.md
      - "2026-12-15 Shipped state checkpoints": results/2026-12-15-shipped-checkpoints.md
      - "2026-12-15 Visual Door checkpoints": results/2026-12-15-visual-door.md
      - "2026-12-15 ManiSkill2 checkpoints": results/2026-12-15-maniskill2.md
      - "2026-12-15 Simulator costs": results/2026-12-15-simulator-costs.md
      - "2026-12-15 Many sessions: bf16 and scale": results/2026-12-15-scale.md
      - "2026-12-15 Outages and soak": results/2026-12-15-reliability.md
      - "2026-12-21 Chaos: SIGTERM and SIGKILL": results/2026-12-21-chaos.md
      - "2026-12-21 Execution under delay": results/2026-12-21-delay.md
      - "2026-12-22 Laddering labels, DDIM steps": results/2026-12-22-laddering.md
      - "2026-12-24 Relocate in real time, quiet": results/2026-12-24-relocate-realtime.md
      - "2026-12-24 DP action horizon, multimodal demos": results/2026-12-24-multimodal-action-horizon.md
      - "2026-12-24 SDP and CP on Relocate": results/2026-12-24-baselines.md
      - "2026-12-24 Adroit Hammer": results/2026-12-24-hammer.md
      - "2026-12-24 ManiSkill3 PushT": results/2026-12-24-pusht.md
      - "2026-12-24 Ablations at 4000 iterations": results/2026-12-24-ablations.md
      - "2026-12-24 DP-EDM's start and clip": results/2026-12-24-edm.md
      - "2026-12-24 Inference delay in lock-step": results/2026-12-24-simulated-delay.md
      - "2026-12-24 Camera Door reads its camera": results/2026-12-24-camera-door.md
      - "2026-12-24 Acts in flight, look-ahead in real time": results/2026-12-24-acts-in-flight.md
      - "2026-12-24 DP async needs a period of slack": results/2026-12-24-async-slack.md
      - "2026-12-25 Camera Door at 8000 iterations": results/2026-12-25-camera-door-8k.md
      - "2026-12-25 StackCube-v1 at 12000 iterations": results/2026-12-25-stackcube-12k.md
      - "2026-12-25 PushChair at 12000 iterations": results/2026-12-25-pushchair-12k.md
      - "2026-12-25 RTC with a core to itself": results/2026-12-25-rtc-one-session.md
      - "2026-12-25 Streaming Diffusion Policy on Door": results/2026-12-25-door-sdp.md
      - "2026-12-25 Multimodal Door demos": results/2026-12-25-multimodal-door.md
      - "2026-12-25 Multimodal Hammer demos": results/2026-12-25-multimodal-hammer.md
      - "2026-12-25 DP-EDM and CP on Door": results/2026-12-25-door-cp.md
      - "2026-12-25 Adroit Pen": results/2026-12-25-pen.md
  - Reference:
      - reference/index.md
      - rnrdp (core): reference/rnrdp.md
      - rnrdp_server: reference/server.md
      - rnrdp_client: reference/client.md
      - rnrdp_sim: reference/sim.md
