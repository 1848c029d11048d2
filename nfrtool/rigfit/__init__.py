"""Layer 4b, rig fitting: the shared solve, openings, neutral and expression fits, blendshapes, dense correspondence, the fit cache."""
