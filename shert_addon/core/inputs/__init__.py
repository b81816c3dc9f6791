"""What the method reads, checked: scan files before any importer sees them (``scan_files``,
``ply_file``, ``gltf_file``, ``text_numbers``, ``scan_sidecars``), a scan's arrays
(``scan``) and checks (``scan_checks``, ``scan_geometry``, ``scan_orientation``), exclusion
masks (``scan_mask``), SDF grids (``sdf``), ECON / ICON folders (``econ``), body parameters
(``params``), motions (``motion``), strict JSON (``json_checks``), pickled tensors
(``torch_pickle``) and which files a command reads and writes (``io_guard``)."""
