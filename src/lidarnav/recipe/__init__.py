"""Recipes: one TOML file that says how a model is made from nothing, and `lidarnav reproduce`.

A recipe (`recipes/cpu.toml`, `recipes/paper.toml`) names the training and validation drives,
the prepare settings, the training settings of the model and of its ablation variants, the
deployment setting and the evaluations. Every setting is spelt as the option of the command that
takes it (`lidarnav simulate`, `prepare`, `train --set`, `drive`), so a recipe reads as the
commands it runs. `spec` reads a recipe into those commands; `reproduce` runs them stage by stage
(simulate, prepare, train, evaluate, report), resumably.
"""
