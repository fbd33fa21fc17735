"""Pipeline stages, one module each: footholds, extract, (train), infer, mapping, planning."""
