"""lidarnav.train: presets, the trainer (`lidarnav train`) and data-parallel training."""
