"""File formats: motion files in (AMASS, .smpl, pose arrays), vertex caches out and back
(PC2, MDD, USD, NPY, OBJ/PLY folders)."""
