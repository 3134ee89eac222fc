site_name: jaxego
site_description: Differentiable, uncertainty-aware ego-motion estimation in JAX
repo_url: https://github.com/jaxego/jaxego
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - admonition
  - tables
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
extra_javascript:
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            members: true
            show_submodules: false
            show_if_no_docstring: false
            heading_level: 2
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - How to choose: how-to-choose.md
  - Examples:
      - Registration Monte Carlo: examples/01_stereo_registration_mc.ipynb
      - Range-profile matching: examples/02_range_profile_matching.ipynb
      - The window filter: examples/03_window_filter.ipynb
      - The Intel log: examples/04_intel_laser_odometry.ipynb
      - Rendered stereo: examples/05_rendered_stereo.ipynb
  - Reproductions: reproductions.md
  - Results on real logs: results/laser-logs.md
  - Coarse-to-fine search: results/scan-match.md
  - The matcher out of the box: results/matcher-defaults.md
  - Ego-motion out of the box: results/egomotion-defaults.md
  - Performance: performance.md
  - Data and licences: data.md
  - Test suite: test-suite.md
  - API reference:
      - geometry: api/geometry.md
      - sensors: api/sensors.md
      - scan_matching: api/scan_matching.md
      - filtering: api/filtering.md
      - calibration: api/calibration.md
      - registration: api/registration.md
      - stereo: api/stereo.md
      - io: api/io.md
      - trajectory: api/trajectory.md
      - pipelines: api/pipelines.md
      - experiments: api/experiments.md
      - sim: api/sim.md
