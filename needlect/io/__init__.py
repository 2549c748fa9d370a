"""The file-format edge: find CT series in a folder from their headers and decode them into a
:class:`~needlect.volume.CTVolume`; read ``.npz`` volumes and the study manifest.

Two steps, so that listing a folder stays cheap and only the series asked for is decoded:

1. :func:`needlect.io.folder.index_folder` walks a folder recursively and reads every file's
   header only.  Files may have any name, any order, any InstanceNumber; several series may be
   mixed with non-DICOM files.
2. :func:`needlect.io.pixels.load_series` decodes the pixels of one series into a float32 HU
   volume, built from the :class:`~needlect.volume.SliceGeometry` its index found.

The modules, from the bytes up:

* :mod:`~needlect.io.dicomraw` reads a plain header without pydicom;
  :mod:`~needlect.io.deflated` inflates a deflated dataset with a bound;
* :mod:`~needlect.io.slices`: one image plane from a header's values (:class:`SliceHeader`);
* :mod:`~needlect.io.headers`: one file's header read and classified (:class:`FileHeader`);
* :mod:`~needlect.io.series`: slices assembled into series (:class:`SeriesInfo`, one
  :class:`~needlect.volume.SliceGeometry` each) and the index of a folder
  (:class:`SeriesIndex`);
* :mod:`~needlect.io.folder`: the walk of a folder, and :func:`index_folder`;
* :mod:`~needlect.io.pixels`: pixel decoding and HU conversion (:func:`load_series`,
  :func:`load_volume`), with :mod:`~needlect.io.codestream` and
  :mod:`~needlect.io.jpeg_decoder` for compressed frames;
* :mod:`~needlect.io.inspect`: the terminal table of ``needlect inspect``;
* :mod:`~needlect.io.npz`: ``.npz`` volumes;
* :mod:`~needlect.io.study`: the study's records (:class:`Study`, :class:`Scan`);
  :mod:`~needlect.io.manifest`: ``study.toml`` read and validated into them;
  :mod:`~needlect.io.resolve`: every scan matched to the one series it names.

Limits (:mod:`needlect.limits`): a file whose header claims more than
``MAX_PIXEL_BYTES_PER_FILE`` bytes of pixel data, or a series of more than ``MAX_VOLUME_VOXELS``
voxels, is refused before anything is allocated.

Nothing is imported here: ``import needlect.io.manifest`` does not load numpy.
"""
