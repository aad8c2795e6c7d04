"""The ``rebal`` section of an experiment: ReBAL of Nagabandi, Clavera et al. (ICLR 2019). Defaults are
their released code's (``iclavera/learning_to_adapt``, [L]); where the paper ([G]) reads differently, the
other reading is an option (docs/baselines.md).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt


class ReBALConfig(BaseModel):
    """ReBAL: an LSTM dynamics model whose hidden state, carried along the episode, is the adaptation."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    hidden: StrictInt = Field(256, ge=1, le=8192, description="LSTM units [L]")
    lr: StrictFloat = Field(1e-2, gt=0.0, le=1.0, description="Adam's step size [L]")
    epochs: StrictInt = Field(50, ge=1, le=100_000, description="passes over the shuffled episodes per fit [L]")
    batch_episodes: StrictInt = Field(10, ge=1, le=10_000, description="whole episodes per gradient step [L]")
    bptt_len: StrictInt = Field(100, ge=1, le=100_000, description="truncated backpropagation: chunk length in steps [L]")
    # [L]'s RNN model holds out 10 % of its data and stops on the same rolling average as GrBAL's; on by
    # default as there (measured on the quick Pendulum run both ways: docs/baselines.md, "Early stopping")
    early_stop: bool = Field(True, description="hold out 10 % of the episodes and stop when their loss rises [L]; False: every epoch, all data")
    # [L] splits each iteration's new data once and keeps its held-out part out of training for good
    # ("persistent"); "redraw" holds out a fresh 10 % of all episodes at every fit
    early_stop_split: Literal["persistent", "redraw"] = Field("persistent", description="validation episodes: each iteration's new ones split once [L], or redrawn at every fit")
    # [L] carries the state along the whole episode; [G] phrases it as "consume the past M, predict the
    # future": window = M re-runs the LSTM from a zero state over the last M real transitions at every step
    window: StrictInt = Field(0, ge=0, le=100_000, description="0: the state of the whole episode so far [L]; M > 0: of its last M transitions [G]")
    # [L] builds tf.nn.rnn_cell.LSTMCell with its defaults: the joint kernel [in + hidden, 4 hidden]
    # Glorot-uniform, biases 0 and a constant 1.0 added to the forget gate ("tensorflow": the same, the 1.0
    # as the forget gate's initial bias, which trains identically); "torch": nn.LSTM's U(+-1/sqrt(hidden))
    # on every weight and bias, no forget-gate offset
    init: Literal["tensorflow", "torch"] = Field("tensorflow", description="LSTM initialization: [L]'s (TensorFlow's LSTMCell) or torch's nn.LSTM")
    # [L] clips nothing; a cap on the gradient norm helps lr 1e-2 on long episodes (0 = off, as [L])
    grad_clip: StrictFloat = Field(0.0, ge=0.0, le=1000000.0, description="clip the gradient norm at this value; 0 = off [L]")
