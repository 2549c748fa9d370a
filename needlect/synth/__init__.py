"""Synthetic phantoms: geometry, needle rendering, DICOM writing, digital-twin experiments."""
