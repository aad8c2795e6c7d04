"""The planner's configuration (docs/paper-and-code.md §5): one typed, validated place for every planning knob."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, model_validator


class PlanConfig(BaseModel):
    """CEM over action sequences with TS-inf particles and adaptive head selection.

    Defaults are the paper's (docs/paper-and-code.md §5). ``selection_len`` is N: head selection scores the N - 1
    transitions among the last N real observations, the newest transition excluded (eq. 3).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    # "cem": the paper's (and every method's) optimizer; "random_shooting": the best of `candidates`
    # uniform sequences, no iterations or warm start (the meta-learning baselines' released planner, [L]: 500 candidates, horizon 10)
    optimizer: Literal["cem", "random_shooting"] = Field("cem", description="cem, or random_shooting ([L])")
    candidates: StrictInt = Field(200, ge=2, le=100_000, description="action sequences sampled per CEM iteration")
    elites: StrictInt = Field(50, ge=1, le=100_000, description="best candidates whose statistics update the sampler")
    iterations: StrictInt = Field(5, ge=1, le=1000, description="CEM iterations per planned action")
    alpha: StrictFloat = Field(0.1, ge=0.0, lt=1.0, description="smoothing: new = alpha old + (1 - alpha) elite")
    horizon: StrictInt = Field(30, ge=1, le=1000, description="planned steps")
    particles_per_member: StrictInt = Field(4, ge=1, le=1000, description="TS-inf particles per ensemble member")
    init_var: StrictFloat = Field(0.25, gt=0.0, le=100.0, description="sampler variance at the start of every plan")
    selection_len: StrictInt = Field(10, ge=1, le=1000, description="N: real observations head selection looks back on")
    head_selection: Literal["adaptive", "average"] = "adaptive"
    # [C] scores each head by the squared error averaged over n_particles = 20 sampled predictions per
    # member; 0 scores the expected squared error of a sample (squared error of the mean + the variance)
    selection_samples: StrictInt = Field(20, ge=0, le=1000, description="sampled predictions per member scoring a head; 0 = expected error")
    # the averaged ablation: [C] samples every head and averages the samples, i.e. a Gaussian with the
    # heads' mean and variance sum(var_h) / H^2; "moments" samples the heads' mean and mean variance
    average_heads: Literal["samples", "moments"] = Field(
        "samples", description="head_selection=average: average sampled predictions [C] or the moments"
    )
    selection_context: Literal["current", "per_step"] = Field(
        "current", description="[C] current context for every history step, or [P] each step's own"
    )
    dtype: Literal["float32", "bfloat16"] = "float32"
    # float32 matmuls on CUDA in TF32 (10-bit mantissa inputs, float32 accumulation) while planning;
    # no effect on a CPU
    tf32: bool = Field(True, description="TF32 matmuls when planning on CUDA")
    compile: bool = Field(False, description="torch.compile the rollout step")

    @model_validator(mode="after")
    def _elites_fit(self) -> PlanConfig:
        if self.elites > self.candidates:
            raise ValueError(f"elites={self.elites} must be <= candidates={self.candidates}")
        return self

    def single_particle(self) -> PlanConfig:
        """This planner with one particle per member: a deterministic model (a family's own point model, the exact
        dynamics) makes all its particles the same."""
        return self.model_copy(update={"particles_per_member": 1})
