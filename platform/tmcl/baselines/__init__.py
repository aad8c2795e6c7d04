"""Baselines that are algorithm families of their own (``ExperimentConfig.algo``), not config overrides
on the ensemble: GrBAL (:mod:`tmcl.baselines.grbal`) and ReBAL (:mod:`tmcl.baselines.rebal`), the
model-based meta-learning methods of Nagabandi, Clavera et al. (ICLR 2019). Each module holds its
model, trainer, agent (the project's MPC through an adaptation and a planner step) and model error."""
