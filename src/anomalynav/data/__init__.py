"""Data and on-disk formats: ANNA patches, sorties, modalities, grids, nav2 maps, stage folders."""
