"""The pieces the baselines add to the actor-critic update, chosen once at construction
(:func:`dmfd_jax.agents.actor_critic.make_actor_critic`) instead of branched on inside it.

Each is a factory returning a NamedTuple of pure functions (the optax shape); the "off" factory returns
the identity, so the update calls every piece unconditionally:

* :class:`Views` (:func:`shift_views`): the observations the losses see. DrQ averages K random-shift
  views of s' in the target and M of s in the critic loss; CURL (RAD) trains on one shifted view;
  K = M = 0 is the batch as sampled.
* :class:`ActorEncoder` (:func:`own_encoder`, :func:`critic_encoder`): which image encoder the actor
  acts and learns through. DrQ / SAC-AE: the first critic's, detached (trained by the Bellman error only).
* :class:`AuxLoss` (:func:`no_aux_loss`, :func:`curl`): an extra actor-loss term with parameters and
  state of its own (``AgentState.aux``). CURL: InfoNCE between the actor's encoder and a momentum key
  encoder, through a bilinear W.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from ..data.buffer import random_shift
from ..types import Observation, Transition
from . import losses
from .networks import ImageEncoder


# ------------------------------------------------------------------------------------------------
class Views(NamedTuple):
    """``target(key, next_obs)`` -> the K >= 1 views of s' the critic target averages;
    ``critic(key, obs)`` -> the M >= 1 views of s the critic loss averages (the first also feeds the actor)."""

    target: Callable[[Any, Observation], list[Observation]]
    critic: Callable[[Any, Observation], list[Observation]]


def shift_views(target_augs: int, q_augs: int, pad: int) -> Views:
    """Independent random-shift views (one offset per sample, as DrQ's / CURL's crops); 0 views: the
    observation as sampled (no key drawn)."""
    return Views(target=_shifts(target_augs, pad), critic=_shifts(q_augs, pad))


def _shifts(n: int, pad: int):
    def views(key, obs: Observation) -> list[Observation]:
        if n == 0:
            return [obs]
        return [obs.replace(image=random_shift(k, obs.image, pad, per_sample=True)) for k in jax.random.split(key, n)]

    return views


# ------------------------------------------------------------------------------------------------
class ActorEncoder(NamedTuple):
    """``sync(actor_params, critic_params) -> actor_params``: the actor's parameters with the encoder
    it should use. Called at init, before the actor loss, and after every update (so the acting copy
    always follows the critic's, and weight decay's move of it is undone)."""

    sync: Callable[[Any, Any], Any]


def own_encoder() -> ActorEncoder:
    """The actor trains its own encoder (DMfD, and CURL's contrastive term on top)."""
    return ActorEncoder(sync=lambda actor_params, critic_params: actor_params)


def critic_encoder() -> ActorEncoder:
    """The actor's encoder replaced by the first critic's (stacked [2, ...] by the critic vmap), detached."""

    def sync(actor_params, critic_params):
        enc = critic_params["params"]["VmapCritic_0"]["ImageEncoder_0"]
        enc = jax.tree.map(lambda x: jax.lax.stop_gradient(x[0]), enc)
        return {**actor_params, "params": {**actor_params["params"], "ImageEncoder_0": enc}}

    return ActorEncoder(sync=sync)


# ------------------------------------------------------------------------------------------------
class AuxLoss(NamedTuple):
    """An extra term of the actor loss with its own differentiated parameters and state.

    * ``init(key, actor_params) -> aux``: the ``AgentState.aux`` it starts from.
    * ``params(aux) -> w``: what the actor's gradient is also taken with respect to.
    * ``prepare(aux, batch, key) -> inputs``: what the term needs that gets no gradient.
    * ``add(loss, actor_params, w, inputs, obs_pi) -> (loss, metrics)``: the actor loss with the term added.
    * ``update(aux, g_w, w, actor_params) -> aux``: the state after the actor step (``actor_params``: updated).
    """

    init: Callable
    params: Callable
    prepare: Callable
    add: Callable
    update: Callable


def no_aux_loss() -> AuxLoss:
    """No extra term: a [] placeholder state (keeps checkpoints simple), nothing added, nothing moved."""
    return AuxLoss(init=lambda key, actor_params: jnp.zeros((), jnp.float32),
                   params=lambda aux: jnp.zeros(()),
                   prepare=lambda aux, batch, key: None,
                   add=lambda loss, actor_params, w, inputs, obs_pi: (loss, {}),
                   update=lambda aux, g_w, w, actor_params: aux)


def curl(weight: float, feature_dim: int, encoder: ImageEncoder, lr: float, encoder_tau: float, pad: int) -> AuxLoss:
    """CURL's InfoNCE on the actor's encoder. The anchor is the view the actor is trained on; the positive
    another random shift of the same s through the momentum key encoder (Polyak rate ``encoder_tau``
    towards the updated actor encoder); W is trained by its own Adam (lr ``lr``).
    ``aux = dict(w, w_opt_state, key_encoder)``."""
    tx = optax.adam(lr)
    positive_view = _shifts(1, pad)

    def encoder_params(actor_params):
        return {"params": actor_params["params"]["ImageEncoder_0"]}

    def init(key, actor_params):  # CURL initialises W ~ U[0, 1) (torch.rand) and the key encoder as a copy
        w = jax.random.uniform(key, (feature_dim, feature_dim), jnp.float32)
        return dict(w=w, w_opt_state=tx.init(w), key_encoder=encoder_params(actor_params))

    def prepare(aux, batch: Transition, key):
        pos = positive_view(key, batch.obs)[0]
        return encoder.apply(aux["key_encoder"], pos.image)

    def add(loss, actor_params, w, z_pos, obs_pi: Observation):
        z_anchor = encoder.apply(encoder_params(actor_params), obs_pi.image)
        l_c = losses.curl_loss(losses.curl_logits(z_anchor, z_pos, w))
        return loss + weight * l_c, dict(curl_loss=l_c)

    def update(aux, g_w, w, actor_params):
        upd, w_opt_state = tx.update(g_w, aux["w_opt_state"], w)
        key_encoder = optax.incremental_update(encoder_params(actor_params), aux["key_encoder"], encoder_tau)
        return dict(w=optax.apply_updates(w, upd), w_opt_state=w_opt_state, key_encoder=key_encoder)

    return AuxLoss(init=init, params=lambda aux: aux["w"], prepare=prepare, add=add, update=update)
