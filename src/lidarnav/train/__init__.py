"""lidarnav.train: presets, which frames an epoch reads, the trainer (`lidarnav train`), its validation
on corrupted scans, heap trimming, and data-parallel training."""
