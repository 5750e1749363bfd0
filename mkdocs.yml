site_name: regtool
site_description: RGB-D registration for single-reference unseen-object 6D pose estimation, on Open3D
docs_dir: docs
site_dir: site
theme:
  name: mkdocs
nav:
  - User guide:
    - Getting started: index.md
    - Your own camera data: camera_data.md
    - Capturing a reference: capturing_references.md
    - Choosing a method: choosing_a_method.md
    - Methods and their options: methods.md
    - The verifier and res.confidence: verifier.md
    - When the confidence is low: low_confidence.md
    - Troubleshooting: troubleshooting.md
    - Running on a GPU: gpu.md
    - Speed of the default call: speed.md
    - Real queries: real_queries.md
    - Benchmarks and BOP datasets: benchmarks.md
    - Training: training.md
    - The registration pipeline: pipeline.md
    - Adding a backend: adding_a_backend.md
    - API reference: reference.md
    - Glossary: glossary.md
    - Citing regtool: citation.md
  - Design notes:
    - How the defaults were chosen: design/choosing_defaults.md
    - The paper's model on real depth: design/full_model_real_depth.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 3
            members_order: source
