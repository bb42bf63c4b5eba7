"""Straightforward reference implementations, for tests and benchmarks only (never on a
training or inference path): `reference.raster` (one OpenCV call per element into every frame
image) and `reference.model` (uncached generation, mask-based capacity dispatch)."""
