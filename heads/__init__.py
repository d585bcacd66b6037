"""The downstream heads, UniAD's chain in miniature: detection (detect.py, its metrics nuscenes_eval.py),
tracking (track.py), online map (mapseg.py), motion (motion.py), future occupancy (occupancy.py) and
planning (plan.py). They read a BEV map (B, C, H, W) and never import the backbone; e2e.py joins them to it."""
