site_name: cangrip
site_description: Hardware-in-the-loop simulation of a fault-tolerant multi-finger gripper's firmware over CAN
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.suggest

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            show_source: false
            show_root_heading: true
            show_submodules: false
            docstring_style: sphinx
            members_order: source
            filters: ["!^_"]

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn

nav:
  - Home: index.md
  - Tutorial:
      - tutorial/index.md
      - From a fresh clone to a first run: tutorial/first-run.md
      - Your first HIL test: tutorial/first-hil-test.md
  - How-to guides:
      - how-to/index.md
      - Write a scenario: how-to/write-a-scenario.md
      - Write a HIL test: how-to/write-a-hil-test.md
      - Replay a field log: how-to/replay-a-field-log.md
      - Connect real hardware: how-to/connect-real-hardware.md
      - Add a message: how-to/add-a-message.md
      - Add a ConfigWrite parameter: how-to/add-a-config-parameter.md
      - Run a fault campaign: how-to/run-a-fault-campaign.md
  - Reference:
      - reference/index.md
      - Command line: reference/cli.md
      - Python API and pytest plugin: api.md
      - Scenario files: reference/scenario.md
      - report.json: reference/report.md
      - DBC messages and signals: reference/dbc.md
      - Wire protocol, codec, E2E: protocol.md
      - Security, authenticated commands: security.md
      - Buses and logs: buses.md
      - Inverse kinematics API: ik.md
      - Plant: plant.md
      - Plant node: plant_node.md
      - Finger MCU: mcu.md
      - Finger MCU node: mcu_node.md
      - Host coordinator: host.md
      - Host node: host_node.md
      - Console: console.md
      - Replay and diff: replay.md
      - Real SocketCAN (vcan): vcan.md
      - Testing: testing.md
      - Hostile-input sweep: hostile-sweep.md
      - Benchmarks: benchmarks.md
      - Performance: performance.md
      - Measured figures: reference/results.md
  - Explanation:
      - explanation/index.md
      - The system: explanation/system.md
      - "The algorithm: IK, control, forces": explanation/algorithm.md
      - The reliability model: explanation/reliability-model.md
      - Reliability (the fault matrix): reliability.md
      - Architecture and layers: architecture.md
      - Runtime (one clock): runtime.md
  - Changelog: changelog.md
