"""The ``grbal``, ``rebal`` and ``pearl`` sections of an experiment: the two model-based meta-learning baselines of
Nagabandi, Clavera et al. (ICLR 2019), "Learning to adapt in dynamic, real-world environments through
meta-reinforcement learning". Defaults are their released code's (``iclavera/learning_to_adapt``, [L]);
where the paper ([G]) reads differently, the other reading is an option (docs/baselines.md).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt

from tmcl.models.config import MAX_LAYERS


class GrBALConfig(BaseModel):
    """GrBAL: a deterministic MLP meta-trained so that one gradient step on the last M real transitions
    adapts it to the environment at hand (MAML on the dynamics model)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    hidden_sizes: tuple[Annotated[StrictInt, Field(ge=1, le=8192)], ...] = Field((512, 512, 512), min_length=1, max_length=MAX_LAYERS, description="ReLU layers of the MLP [L]")
    past_len: StrictInt = Field(16, ge=1, le=1000, description="M: real transitions the inner step adapts on [L]")
    future_len: StrictInt = Field(16, ge=1, le=1000, description="K: transitions the adapted model is scored on in meta-training [L]")
    meta_batch: StrictInt = Field(10, ge=1, le=10_000, description="segments (tasks) per outer step [L]")
    inner_lr: StrictFloat = Field(1e-3, gt=0.0, le=10.0, description="alpha, the inner step size (its initial value when learned)")
    # [G]'s Algorithm 1 also meta-trains the update rule's parameters (the step size); [L] keeps it fixed
    learn_inner_lr: bool = Field(False, description="meta-train log(alpha) with the weights ([G]); False: fixed ([L])")
    inner_steps: StrictInt = Field(1, ge=1, le=100, description="gradient steps of the adaptation ([G], [L]: 1)")
    # False: the full second-order meta-gradient through the inner step ([L] differentiates through it)
    first_order: bool = Field(False, description="drop the inner gradient's own gradient (first-order MAML)")
    lr: StrictFloat = Field(1e-3, gt=0.0, le=1.0, description="Adam's step size of the outer (meta) update [L]")
    epochs: StrictInt = Field(100, ge=1, le=100_000, description="passes per fit; one is ceil(N / (meta_batch (M + K))) outer steps [L]")
    # [L] stops on a 10 % validation split when the rolling average (persistence 0.99) of the pre-adaptation
    # loss rises; False runs every epoch on all the data (the protocol's reading for the ensemble methods)
    early_stop: bool = Field(True, description="hold out 10 % of the episodes and stop when their loss rises [L]; False: every epoch, all data")
    # [L] splits each iteration's new data once and keeps its held-out part out of training for good
    # ("persistent"); "redraw" holds out a fresh 10 % of all episodes at every fit
    early_stop_split: Literal["persistent", "redraw"] = Field("persistent", description="validation episodes: each iteration's new ones split once [L], or redrawn at every fit")
    # [L] adapts on the window that ends one transition before the newest (and so starts once M + 2
    # observations exist); False adapts on the newest M transitions
    skip_newest: bool = Field(True, description="leave the newest real transition out of the adaptation window [L]")

    @property
    def adapt_after(self) -> int:
        """Real transitions an episode needs before the agent adapts (until then it plans with theta)."""
        return self.past_len + int(self.skip_newest)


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


class PEARLConfig(BaseModel):
    """[O]'s defaults (``configs/default.py``, the rand-params configs)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    latent_dim: StrictInt = Field(5, ge=1, le=1024, description="z's dimension [O]")
    encoder_hidden: tuple[Annotated[StrictInt, Field(ge=1, le=8192)], ...] = Field((200, 200, 200), min_length=1, max_length=MAX_LAYERS, description="encoder MLP [O]")
    hidden: tuple[Annotated[StrictInt, Field(ge=1, le=8192)], ...] = Field((300, 300, 300), min_length=1, max_length=MAX_LAYERS, description="Q, V and policy MLPs [O]")
    reward_scale: StrictFloat = Field(5.0, gt=0.0, le=10000.0, description="rewards times this in the Q target: SAC's temperature [O]")
    discount: StrictFloat = Field(0.99, gt=0.0, le=1.0)
    tau: StrictFloat = Field(0.005, gt=0.0, le=1.0, description="Polyak rate of the target V")
    lr: StrictFloat = Field(3e-4, gt=0.0, le=1.0, description="Adam, every network [O]")
    kl_weight: StrictFloat = Field(0.1, ge=0.0, le=1000.0, description="lambda of the KL term (oyster#24: it matters) [O]")
    meta_batch: StrictInt = Field(10, ge=1, le=10_000, description="tasks per gradient step ([O] rand-params: 10)")
    batch_size: StrictInt = Field(256, ge=1, le=1_048_576, description="RL transitions per task per step [O]")
    context_batch: StrictInt = Field(100, ge=1, le=1_048_576, description="context transitions per task per step [O]")
    policy_mean_reg: StrictFloat = Field(1e-3, ge=0.0, le=100.0)
    policy_std_reg: StrictFloat = Field(1e-3, ge=0.0, le=100.0)
    # [O] (rlkit's Mlp): hidden weights U(+-1/sqrt(out features)), hidden biases 0.1, output layers
    # U(+-3e-3), the policy's mean and log-std layers U(+-1e-3); "torch": nn.Linear's own initialization.
    # Measured on one Pendulum (bench.pearl_learning --check sac): "torch" does not learn in 20k steps
    init: Literal["oyster", "torch"] = Field("oyster", description="weight initialization: [O]'s (rlkit) or torch's default")
    # the protocol's side (docs/baselines.md, PEARL): which training episodes act with z ~ prior (and feed
    # the encoder's context) - a fraction, drawn by the episode's seed - the others with z ~ the posterior
    # of their task's newest context; the fit's gradient steps per env step collected this iteration
    prior_frac: StrictFloat = Field(0.4, ge=0.0, le=1.0, description="training episodes acting with z ~ prior [O]: 400 of 1000 steps")
    updates_per_step: StrictFloat = Field(0.8, gt=0.0, le=100.0, description="gradient steps per env step collected [O]: 4000 per 5000")
    context_episodes: StrictInt = Field(2, ge=1, le=10_000, description="a task's context: its newest prior episodes [O]: 400 steps")
    # "param": the training parameter is the task id (meta-training reads it, as meta-RL methods do; a
    # task's context is its newest prior episodes); "episode": label-free, every training episode is its
    # own task (RL batch and context from that episode), and a posterior episode acts with z sampled
    # from the posterior of its own transitions so far, updated every step
    task_id: Literal["param", "episode"] = Field("param", description="what a task is: the training parameter [O], or each episode (label-free)")
    explore_episodes: StrictInt = Field(2, ge=0, le=100, description="evaluation: episodes with z ~ prior before the scored one [O]")
    # [O] runs every evaluation trajectory with the deterministic policy (eval_deterministic=True), the
    # exploration ones included, each with a fresh z ~ prior; "sampled" explores with the policy's samples
    explore_actions: Literal["deterministic", "sampled"] = Field("deterministic", description="exploration episodes' actions: the policy's mean [O] or its samples")
    # [O]'s infer_posterior samples z from q(z | c) for the scored episode; "mean" takes the posterior's mean
    eval_z: Literal["sample", "mean"] = Field("sample", description="the scored episode's z: a sample of the posterior [O] or its mean (eval_mode=explore)")
    # "all": the posterior of every exploration transition [O]; "sampled": of context_batch of them, as in training
    eval_context: Literal["all", "sampled"] = Field("all", description="the scored episode's context [O]: all")
    # "explore": explore_episodes with z ~ prior, then the scored episode with their posterior [O];
    # "online": no exploration, the scored episode's own transitions so far, the posterior updated after
    # every step (not [O]'s protocol; the closest to how the model-based methods adapt)
    eval_mode: Literal["explore", "online"] = Field("explore", description="evaluation: explore first [O], or the posterior online within the scored episode")
