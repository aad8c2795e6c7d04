"""How the model is fit, the ``train`` section of an experiment (docs/paper-and-code.md §1, §3, §4).

Defaults are T-MCL as [C] runs it. The methods of §6 set: PETS and multi-headed PETS ``oracle=False,
cadm_losses=False``; MCL ``segment_len=1``; T-MCL without context ``cadm_losses=False``; CaDM
``cadm_losses=True`` with a single head.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    segment_len: StrictInt = Field(10, ge=1, le=1000, description="M, transitions per segment of the oracle loss (eq. 2)")
    # "window": [C], fixed consecutive windows, heads stamped at each epoch's start;
    # "random": [P], each segment's M transitions drawn at random from one trajectory, per minibatch
    segments: Literal["window", "random"] = "window"
    warmup_iterations: StrictInt = Field(3, ge=0, le=100_000, description="iterations 0..n-1 train every head on every sample")
    # False: every head learns from every sample at every iteration (multi-headed PETS)
    oracle: bool = True
    epochs: StrictInt = Field(50, ge=1, le=100_000, description="passes over the data per fit (paper 50; Pendulum 5)")
    batch_size: StrictInt = Field(256, ge=1, le=1_048_576, description="samples per gradient step")
    lr: StrictFloat = Field(1e-3, gt=0.0, le=1.0)
    # resample the data with replacement per member at each fit: [C] does, [P] says it does not
    bootstrap: bool = True
    # [C]: per member and head, the mean loss of that head's samples, summed over heads;
    # False: [P]'s plain expectation over segments of the min-head loss
    per_head_mean: bool = True
    # CaDM's auxiliary losses (docs/paper-and-code.md §4): each sample also predicts its next cadm_future_len
    # transitions with its own context, and a backward model is trained with weight backward_weight
    cadm_losses: bool = True
    cadm_future_len: StrictInt = Field(5, ge=1, le=1000, description="F, transitions predicted from one context")
    backward_weight: StrictFloat = Field(0.5, ge=0.0, le=100.0, description="weight of the backward model's loss; 0 = none")
    # [C] decays every head at every step (its decay is a function of the weights alone), so a head that
    # won no sample in a batch still gets the decay's gradient, which Adam scales up to a full-size step;
    # False decays only the heads that have samples in the batch (a head that won nothing is left alone)
    decay_idle_heads: bool = True
    score_chunk: StrictInt = Field(8192, ge=1, le=1_048_576, description="rows per no-grad pass when scoring windows")
    # torch.compile (inductor) of the minibatch's forward pass and losses (and so of their backward): the
    # same arithmetic with the small elementwise ops fused; the first fit pays the compilation
    # (docs/performance.md, "Fitting")
    compile: bool = Field(False, description="torch.compile the minibatch forward and loss (same arithmetic, fused)")
