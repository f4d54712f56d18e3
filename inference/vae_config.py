"""The structured VAE's configuration (``VAEConfig``: network sizes, loss constants, the
decoder, the latent prior, the observation model's prediction, the encoder's inputs) and each
scenario's default (``default_config``, from the scenario's ``vae_defaults``). The model itself
is ``vae.StructuredVAE``."""
from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from types import MappingProxyType

from bayes_inverse.envs.scenarios import SCENARIOS

#: the decoders (``VAEConfig.decoder``)
DECODERS = ("mlp", "identity")
#: the latent priors (``VAEConfig.latent_prior``)
LATENT_PRIORS = ("normal", "mixture")
#: the observation model's prediction of a window (``VAEConfig.prediction``)
PREDICTIONS = ("open_loop", "closed_loop", "closed_loop_braking")


@dataclass(frozen=True)
class VAEConfig:
    """Network sizes and loss constants (defaults: the paper's intersection VAE)."""

    latent_dim: int = 16
    encoder_hidden: tuple[int, ...] = (128, 128)
    decoder_hidden: tuple[int, ...] = (80, 80)
    likelihood_variance: float = 0.5  #: sigma^2 of the observation model, normalized units
    kl_weight: float = 1.0
    std_floor: float = 1e-6
    posterior_components: int = 1  #: Gaussian components of q(z | y) (1: the paper's)
    prediction_horizon: int = 0  #: horizon of the decoder's game (0: the scenario's; see observation_model)
    #: bound on the decoder's pre-``tanh`` outputs during training (0: none, the paper's): each
    #: sample's loss gains ``sum relu(|a| - bound)^2``, which keeps decoded parameters off the
    #: saturated box edges, where ``tanh`` passes almost no gradient back (module docstring)
    preactivation_bound: float = 0.0
    #: the decoder from the latent to the pre-activations: ``"mlp"`` (the paper's, sizes
    #: ``decoder_hidden``) or ``"identity"`` (the latent is the pre-activations, one to one:
    #: ``latent_dim`` = the hidden parameters' number; for a mixture prior fitted by
    #: ``empirical_bayes``)
    decoder: str = "mlp"
    #: the latent prior: ``"normal"`` (``N(0, I)``, the paper's) or ``"mixture"`` (a diagonal
    #: Gaussian mixture of ``prior_components`` components, held in the model's buffers and set by
    #: ``set_latent_prior``, e.g. fitted by ``empirical_prior``; training by gradient leaves it
    #: fixed). With ``decoder = "identity"`` (the latent is the decoder's pre-activations, one to
    #: one: ``theta_h = squash(z)``, ``latent_dim`` = the hidden parameters' number) the prior on
    #: the hidden parameters is that mixture squashed onto the box.
    latent_prior: str = "normal"
    prior_components: int = 2
    #: how the game layer predicts a window: ``"open_loop"`` (one equilibrium plan of horizon
    #: ``prediction_horizon``, the paper's; differentiable) or ``"closed_loop"`` (the scenario's
    #: own receding-horizon play, re-planned every step, which the windows come from:
    #: ``observation_model.rollout_window``; ``W`` solves per window, forward only, so the ELBO
    #: cannot train through it: its prior is fitted by ``empirical_prior`` and its encoder by
    #: ``forward_kl``; ``prediction_horizon`` does not apply; a rollout in which a re-plan failed
    #: is not a prediction: likelihood 0) or ``"closed_loop_braking"`` (the same rollouts, and one
    #: whose failed re-plans braked, as the episodes' own steps did, is a prediction too: the
    #: episodes' process exactly, at the price of counting a parameter whose games fail as one
    #: that brakes)
    prediction: str = "open_loop"
    #: whether the encoder also sees the window's start state ``before`` and the known
    #: parameters (False: the window only, the paper's). The likelihood conditions on both, so
    #: the exact posterior is ``p(z | y, before, theta_known)``; where the observed features leave
    #: part of the state out (the highway observes speeds, not positions, so a window alone
    #: cannot say how close the human is behind the robot, i.e. whether it is blocked) the
    #: window alone cannot give it. The context is normalized by ``context_mean`` and
    #: ``context_std`` (``set_context_statistics``), and every encoder call needs it.
    encoder_context: bool = False
    #: a robust observation model (0: none, the paper's Gaussian): a share ``epsilon`` of windows
    #: is explained by a broad component of variance ``outlier_variance`` about the same
    #: prediction, ``p(y | theta) = (1 - eps) N(y; f(theta), s^2 I) + eps N(y; f(theta), s_o^2 I)``
    #: (``StructuredVAE.negative_log_likelihood``). Where a window can come from another
    #: equilibrium of the same game than the one the prediction reaches (the 4-player closed loop
    #: replayed at the true parameters reproduces 94 % of its windows:
    #: ``research/closed_loop_fallbacks.py``), the Gaussian alone gives the true parameters a
    #: likelihood near 0 on such a window, and an episode's pooled windows pull the fit to
    #: whatever parameters come closest to it; the broad component bounds what one window can say
    outlier_share: float = 0.0
    outlier_variance: float = 1.0  #: s_o^2 of the broad component, normalized units (> likelihood_variance)
    #: the observation model's variance per observed feature, normalized units (``()``: every
    #: feature ``likelihood_variance``): where the data's observation noise differs between
    #: features in z-scored units, ``p(y | theta) = N(y; f(theta), diag(s_f^2))``, the same per
    #: window step. Gaussian observation model only (no ``outlier_share``); the empirical-Bayes
    #: fits take the scalar one
    feature_variances: tuple[float, ...] = ()

    def to_dict(self) -> dict:
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        if not d["feature_variances"]:  # the scalar model's files stay as they were
            del d["feature_variances"]
        return d

    @staticmethod
    def from_dict(d: dict) -> VAEConfig:
        """The configuration of a saved model. The entries of variants removed from the library
        (``REMOVED``) are accepted at the value that turned them off, which every shipped model
        has, and refused otherwise; any other unknown entry is refused."""
        d = dict(d)
        for k, off in REMOVED.items():
            if k in d:
                v = d.pop(k)
                if v != off:
                    raise ValueError(f"this model uses {k}={v!r}, a variant removed from the library (the last "
                                     f"commit that had it: {REMOVED_IN}; see the docs' research log)")
        fields = {f.name for f in dataclasses.fields(VAEConfig)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"unknown VAEConfig entries {unknown}; known: {sorted(fields)}")
        for k in ("encoder_hidden", "decoder_hidden", "feature_variances"):
            if k in d:
                d[k] = tuple(d[k])
        if d.get("decoder") == "flow":
            raise ValueError(f"this model uses decoder='flow', a variant removed from the library (the last commit "
                             f"that had it: {REMOVED_IN}; see the docs' research log)")
        return VAEConfig(**d)


def noise_feature_variances(noise_std, feature_std) -> tuple[float, ...]:
    """``VAEConfig.feature_variances`` matching observation noise: the noise's standard
    deviations ``(F,)`` (scenario units, ``envs.noise``) in a model's z-scored feature units,
    squared, ``(noise_std / feature_std)^2``. Exact features (std 0, such as the robot's own)
    get the smallest noisy feature's variance (the least noisy one's weight, as
    ``mle.noise_feature_weights`` gives them), so that they are not taken as exact."""
    import numpy as np

    s = np.asarray(noise_std, dtype=np.float64).reshape(-1)
    f = np.asarray(feature_std, dtype=np.float64).reshape(-1)
    if s.shape != f.shape or not np.isfinite(s).all() or (s < 0).any() or not (f > 0).all():
        raise ValueError(f"noise_feature_variances needs standard deviations >= 0 and feature scales > 0 of one "
                         f"shape, got {s.tolist()} and {f.tolist()}")
    v = (s / f) ** 2
    if not (v > 0).any():
        raise ValueError("noise_feature_variances needs some noisy feature (every standard deviation is 0)")
    v[v == 0] = v[v > 0].min()
    return tuple(float(x) for x in v)


#: configuration entries of variants that did not pay and were removed, with the value that
#: turned each off (free bits, the importance-weighted / PIWAE / DReG bounds, the flow decoder)
REMOVED = MappingProxyType({"free_bits": 0.0, "importance_samples": 1, "encoder_bound": "iwae", "flow_layers": 4})
REMOVED_IN = "868717d"


def default_config(scenario) -> VAEConfig:
    """The VAE's configuration for a scenario: ``VAEConfig`` with the scenario's ``vae_defaults``
    (the paper's sizes; the highway's latent is one-dimensional; a 20-step prediction horizon
    for 15-step windows, see ``observation_model``)."""
    return VAEConfig(**dict(getattr(scenario, "vae_defaults", {})))


#: per scenario name, ``default_config`` of its class (a read-only view: a scenario's
#: ``vae_defaults`` is where its configuration is set)
DEFAULT_CONFIGS = MappingProxyType({name: default_config(cls) for name, cls in SCENARIOS.items()})
