# Software environment of every rule (for `--sdm conda`). The project is normally run from the
# virtualenv that `make demo` / `make test` create; this file mirrors it for conda users.
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python=3.11
  - pip
  - libusb  # open3d's system dependency
  - pip:
      - -e ../..
