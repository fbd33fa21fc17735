"""Networks and the estimator of the eight methods (torch is imported by the submodules only).

- ``methods``: the Table I registry and device parsing (no torch: the CLI checks options
  with it before loading torch).
- ``encoder``, ``autoencoder``, ``svdd``, ``flow``: the networks, each with its patch path
  and, next to it, its fast dense path over a whole frame.
- ``anomaly``: ``AnomalyModel`` (encoder + one head), what a fitted ``Detector`` holds.
- ``train``: presets and the one training loop; ``detector``: the ``Detector`` estimator.
"""
