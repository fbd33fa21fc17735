"""Data and on-disk formats: patches (ANNA), sorties, modalities, grids, nav2 maps, stage folders."""
