"""The dynamics model's configuration, the ``model`` section of an experiment (docs/paper-and-code.md §3).

Defaults are the paper's model. The methods of §6 differ only in these fields and the ``train`` ones:
PETS is ``num_heads=1, context_at="none"``; multi-headed PETS ``num_heads=3, context_at="none"``; CaDM
``num_heads=1, context_at="input"``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, model_validator

# the most layers a network may have (a longer list is a typo or an attack on the memory, not a model)
MAX_LAYERS = 64


class ModelConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    ensemble_size: StrictInt = Field(5, ge=1, le=100, description="E, independently trained members")
    num_heads: StrictInt = Field(3, ge=1, le=64, description="H, Gaussian prediction heads per member")
    hidden_sizes: tuple[Annotated[StrictInt, Field(ge=1, le=8192)], ...] = Field((200, 200, 200, 200), min_length=1, max_length=MAX_LAYERS)
    # coefficient c of c * |W|^2 / 2 per hidden layer; biases are not decayed
    hidden_decays: tuple[Annotated[StrictFloat, Field(ge=0.0, le=1.0)], ...] = Field((2.5e-5, 5e-5, 7.5e-5, 7.5e-5), max_length=MAX_LAYERS + 1)
    head_decay: StrictFloat = Field(1e-4, ge=0.0, le=1.0, description="decay of each head's mean and log-variance layer")
    context_len: StrictInt = Field(10, ge=0, le=1000, description="K, past transitions the context encoder reads; 0 = none")
    context_dim: StrictInt = Field(10, ge=1, le=1024, description="C, width of the context vector g(tau)")
    context_hidden_sizes: tuple[Annotated[StrictInt, Field(ge=1, le=8192)], ...] = Field((256, 128, 64), min_length=1, max_length=MAX_LAYERS)
    # "heads": concatenated to the backbone output (T-MCL, [C]); "input": to the network input (CaDM)
    context_at: Literal["heads", "input", "none"] = "heads"
    # [C] builds the encoder's decay (these values; its output layer reuses the last) but never applies it
    context_decay: bool = False
    context_decays: tuple[Annotated[StrictFloat, Field(ge=0.0, le=1.0)], ...] = Field((2.5e-5, 5e-5, 7.5e-5, 7.5e-5), max_length=MAX_LAYERS + 1)
    max_logvar_init: StrictFloat = Field(0.5, ge=-20.0, le=20.0)
    min_logvar_init: StrictFloat = Field(-10.0, ge=-20.0, le=20.0)
    logvar_bound_coef: StrictFloat = Field(0.01, ge=0.0, le=1.0, description="loss += coef * (sum max_logvar - sum min_logvar)")
    norm_eps: StrictFloat = Field(1e-6, gt=0.0, le=1.0, description="floor of the normalizer's standard deviations")

    @model_validator(mode="after")
    def _check_lengths(self) -> ModelConfig:
        if len(self.hidden_decays) != len(self.hidden_sizes):
            raise ValueError(
                f"model.hidden_decays has {len(self.hidden_decays)} entries but model.hidden_sizes has "
                f"{len(self.hidden_sizes)}: give one decay per hidden layer"
            )
        if len(self.context_decays) != len(self.context_hidden_sizes) + 1:
            raise ValueError(
                f"model.context_decays has {len(self.context_decays)} entries: give one per context "
                f"encoder layer, {len(self.context_hidden_sizes) + 1} (hidden layers and the output)"
            )
        if self.min_logvar_init >= self.max_logvar_init:
            raise ValueError(
                f"model.min_logvar_init={self.min_logvar_init} must be below "
                f"model.max_logvar_init={self.max_logvar_init}"
            )
        return self

    @property
    def uses_context(self) -> bool:
        """Whether the model reads a context: ``context_at`` is not "none" and ``context_len`` > 0."""
        return self.context_at != "none" and self.context_len > 0
