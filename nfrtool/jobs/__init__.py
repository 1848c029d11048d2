"""Layer 6, jobs: file-level work (read, prepare, run a back end, map back, write): retarget, standardize/augment/render over files, deformation transfer, the demo."""
