"""Tissue dissection simulator: tet meshes (``mesh``), quasi-static Neo-Hookean mechanics (``fem``), scenes,
camera, labels and incision (SPEC sections 1, 3, 4, 6, 7; issue 3)."""
