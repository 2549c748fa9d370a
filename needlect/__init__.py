"""needlect: measure a puncture needle in CT and calibrate a CT-guided puncture robot.

Conventions used throughout the package (stated once, here):

* Volumes are indexed ``(slice, row, col)``; ``slice`` runs along the slice normal in ascending
  position, ``row`` down the image (DICOM column direction cosine), ``col`` across it (DICOM row
  direction cosine).
* Patient coordinates are DICOM patient coordinates (LPS: +x to the patient's left, +y posterior,
  +z superior) in millimetres.  ``patient_from_voxel`` maps homogeneous ``(slice, row, col, 1)``
  to LPS mm.
* Angles are radians inside the package and degrees at the edges (CLI, JSON, manifest); the unit
  is part of every name that holds one (``theta_r_deg``).
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
