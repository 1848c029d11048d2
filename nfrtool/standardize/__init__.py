"""Layer 4a, standardization: template, repair, pose, cut, report, the canonical frame."""
