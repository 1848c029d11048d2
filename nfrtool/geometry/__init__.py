"""Layer 1, geometry: mesh arrays, operators, Poisson solves, alignment, proximity, remeshing and rendering. Imports core only."""
