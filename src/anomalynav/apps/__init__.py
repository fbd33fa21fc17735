"""Applications on top of the library: the ``anomalynav`` command line and the end-to-end demo."""
