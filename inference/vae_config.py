"""The structured VAE's configuration (``VAEConfig``: network sizes, loss constants, the
decoder, the latent prior, the observation model's prediction, the encoder's inputs) and each
scenario's default (``default_config``, from the scenario's ``vae_defaults``). The model itself
is ``vae.StructuredVAE``."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from types import MappingProxyType

from bayes_inverse.envs.scenarios import SCENARIOS

#: the bounds that may train the encoder of an importance-weighted model (``VAEConfig.encoder_bound``)
ENCODER_BOUNDS = ("iwae", "elbo", "dreg")
#: the decoders (``VAEConfig.decoder``)
DECODERS = ("mlp", "flow", "identity")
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
    #: free bits (Kingma et al., 2016) in nats per latent dimension (0: none, the paper's): the
    #: training loss charges each dimension's KL averaged over the batch only above this
    #: floor, so the encoder may use a dimension up to that much information for free
    #: (single-component posteriors; the validation loss stays the plain negative ELBO)
    free_bits: float = 0.0
    #: importance samples ``k`` of the training bound (1: the ELBO, the paper's; ``k > 1``: the
    #: importance-weighted bound of Burda et al., 2016, ``k`` game solves per window; single-
    #: component posteriors; see the module docstring)
    importance_samples: int = 1
    #: the bound that trains the encoder when ``importance_samples > 1``: ``"iwae"`` (the
    #: importance-weighted bound, as the decoder; the encoder becomes a wide proposal) or
    #: ``"elbo"`` (the ELBO of the same ``k`` samples, so the encoder stays an approximation of
    #: the posterior while the decoder trains on the tighter bound; PIWAE, Rainforth et al.,
    #: 2018, with the encoder on the ELBO) or ``"dreg"`` (the importance-weighted bound, as
    #: ``"iwae"``, with the doubly reparameterized gradient estimator of Tucker et al., 2019,
    #: whose signal-to-noise ratio grows with ``k`` where the plain estimator's falls). The same
    #: ``k`` solves per window in each case.
    encoder_bound: str = "iwae"
    #: the decoder from the latent to the pre-activations: ``"mlp"`` (the paper's, sizes
    #: ``decoder_hidden``) or ``"flow"`` (``flow_decoder.CouplingFlow``: a bijection, so the learned
    #: prior has a density on the whole box; needs ``latent_dim`` = the hidden parameters' number;
    #: ``flow_layers`` coupling layers whose networks have sizes ``decoder_hidden``)
    decoder: str = "mlp"
    flow_layers: int = 4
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
    #: ``benchmarks/closed_loop_fallbacks.py``), the Gaussian alone gives the true parameters a
    #: likelihood near 0 on such a window, and an episode's pooled windows pull the fit to
    #: whatever parameters come closest to it; the broad component bounds what one window can say
    outlier_share: float = 0.0
    outlier_variance: float = 1.0  #: s_o^2 of the broad component, normalized units (> likelihood_variance)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict) -> VAEConfig:
        d = dict(d)
        for k in ("encoder_hidden", "decoder_hidden"):
            d[k] = tuple(d[k])
        return VAEConfig(**d)


def default_config(scenario) -> VAEConfig:
    """The VAE's configuration for a scenario: ``VAEConfig`` with the scenario's ``vae_defaults``
    (the paper's sizes; the highway's latent is one-dimensional; a 20-step prediction horizon
    for 15-step windows, see ``observation_model``)."""
    return VAEConfig(**dict(getattr(scenario, "vae_defaults", {})))


#: per scenario name, ``default_config`` of its class (a read-only view: a scenario's
#: ``vae_defaults`` is where its configuration is set)
DEFAULT_CONFIGS = MappingProxyType({name: default_config(cls) for name, cls in SCENARIOS.items()})
