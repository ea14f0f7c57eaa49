"""Files in and out: ``readers`` (the table of loaders, one format a module: ply, off, obj,
vtk, json_arrays, via_trimesh for STL and GLB), ``writers`` (JSON, VTK, PLY geometry)."""
