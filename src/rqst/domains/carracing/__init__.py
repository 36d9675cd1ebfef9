"""Car Racing: Gymnasium's `CarRacing-v3` from pixels, with ground-truth labels per step."""
