"""The ways in for people and programs: ``cli`` (the ``currents`` command), ``client`` (the
HTTP client), ``python`` (the in-process API behind ``service.distance`` and friends),
``torch`` (the PyTorch bridge) and ``plots`` (the pictures the CLI and the API draw)."""
