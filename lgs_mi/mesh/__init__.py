"""Meshes from surfels: TSDF fusion + marching cubes + cleanup (``tsdf``), garment faces by a 3D vote
(``garment``), and geometry evaluation against ground truth (``evaluate``)."""
