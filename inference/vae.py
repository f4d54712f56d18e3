"""The structured VAE: an encoder MLP, a decoder MLP, and the game solver as the last layer.

Generative model (paper, Sec. 4): ``z ~ N(0, I)``, hidden parameters ``theta_h = d(z)``
(decoder MLP, squashed by ``tanh`` onto the scenario's box of hidden parameters), and the
observation window ``y ~ N(T(theta; x_k), sigma^2 I)`` in normalized units, where
``T(theta; x_k)`` is the equilibrium of the scenario's game from the state just before the
window ``x_k`` with ``theta`` = the known parameters with the hidden entries set to
``theta_h``, observed through the scenario's features. Inference model:
``q(z | y) = N(mu(y), diag(s(y)^2))`` (encoder MLP; ``s = softplus + 1e-6``), or with
``posterior_components = K > 1`` a mixture ``sum_k pi_k(y) N(mu_k(y), diag(s_k(y)^2))`` (the
encoder also gives the weights' logits), so that a window that two modes explain can keep both.

Per-sample loss (the negative ELBO, Monte Carlo with one reparameterized sample
``z = mu + s * eps``)::

    l = ||y_n - yhat_n||^2 / (2 sigma^2) + beta * KL(N(mu, s^2) || N(0, I))
    KL = 1/2 sum_j (mu_j^2 + s_j^2 - 1 - 2 log s_j)

(the constant of the Gaussian likelihood omitted). With K components the expectation over the
component is exact and each component has one reparameterized sample (K game solves per
window)::

    l = sum_k pi_k [ ||y_n - yhat_nk||^2 / (2 sigma^2) + beta * (log q(z_k | y_n) - log N(z_k; 0, I)) ]

with ``log q`` the mixture's density (a one-sample estimate of the KL, which has no closed
form). ``y_n`` and ``yhat_n`` are z-scored with
the training set's per-feature statistics; ``sigma^2 = 0.5`` reproduces the reference's plain
squared error. The reference computed the KL as if ``s`` were a variance; this is the correct
Gaussian KL. Samples whose game solve did not converge are excluded from the loss (and
counted), never trained on.

Sizes default to the paper's: window features ``W * F`` -> 128 -> 128 -> ``2 * 16`` and
16 -> 80 -> 80 -> ``h`` (ReLU). The highway uses a 1-d latent.

With ``latent_prior = "mixture"`` the latent prior ``N(0, I)`` is replaced by a diagonal Gaussian
mixture ``p(z)`` held in the model's buffers (``set_latent_prior``; gradient training leaves it
fixed), and every ``log N(z; 0, I)`` above by ``log p(z)`` (the single-component KL, which has
no closed form then, by the one-sample estimate ``log q(z | y) - log p(z)``). With ``decoder =
"identity"`` as well, ``theta_h = squash(z)``: the prior of the hidden parameters is the mixture
itself on the decoder's pre-activation scale, which ``empirical_prior`` fits to the training
windows' marginal likelihood directly (Monte Carlo EM through batched solves) rather than
through the ELBO's bound; the encoder is then trained on the ELBO with that prior fixed.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import torch
from bayes_inverse.solver import GameSolution, SolverOptions, WarmStart
from torch import nn
from torch.nn import functional as F

from .latent_prior import LatentPrior, mixture_log_density
from .networks import mlp
from .observation_model import Rollout, predict_window, robust_log_components, rollout_window
from .vae_config import (  # noqa: F401 (the configuration, re-exported: ``from .vae import VAEConfig``)
    DECODERS,
    DEFAULT_CONFIGS,
    LATENT_PRIORS,
    PREDICTIONS,
    VAEConfig,
    default_config,
)

Tensor = torch.Tensor

@dataclass
class ELBOTerms:
    loss: Tensor  # scalar: mean per-sample loss over converged samples
    reconstruction: Tensor  # (B,) per-sample reconstruction term
    kl: Tensor  # (B,) per-sample KL
    converged: Tensor  # (B,) bool
    theta_hidden: Tensor  # (B, h) decoded hidden parameters
    solution: GameSolution


class StructuredVAE(LatentPrior, nn.Module):
    """Structured VAE of one scenario (see the module docstring).

    Args:
        scenario: the scenario (game, hidden parameters and their box, observed features).
        config: network sizes and loss constants.
        feature_mean, feature_std: ``(F,)`` normalization statistics of the observed features.
    """

    def __init__(self, scenario, config: VAEConfig | None = None, feature_mean: Tensor | None = None,
                 feature_std: Tensor | None = None):
        super().__init__()
        self.scenario = scenario
        self.config = config or default_config(scenario)
        W, Fd, h = scenario.window, scenario.feature_dim, scenario.hidden_dim
        K = self.config.posterior_components
        if not isinstance(K, int) or K < 1:
            raise ValueError(f"posterior_components must be an integer >= 1, got {K!r}")
        if self.config.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {self.config.decoder!r}")
        if self.config.decoder == "identity" and self.config.latent_dim != h:
            raise ValueError(f"a {self.config.decoder} decoder maps the latent one to one onto the {h} hidden parameters: "
                             f"latent_dim must be {h}, got {self.config.latent_dim}")
        if self.config.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.config.prediction!r}")
        if self.config.latent_prior not in LATENT_PRIORS:
            raise ValueError(f"latent_prior must be one of {LATENT_PRIORS}, got {self.config.latent_prior!r}")
        P = self.config.prior_components
        if not isinstance(P, int) or P < 1:
            raise ValueError(f"prior_components must be an integer >= 1, got {P!r}")
        if not 0 <= self.config.outlier_share < 1:
            raise ValueError(f"outlier_share must be in [0, 1), got {self.config.outlier_share!r}")
        if self.config.outlier_share and not self.config.outlier_variance > self.config.likelihood_variance:
            raise ValueError(f"outlier_variance must exceed likelihood_variance ({self.config.likelihood_variance}), "
                             f"got {self.config.outlier_variance!r}")
        fv = self.config.feature_variances
        if fv:
            if len(fv) != Fd or any(isinstance(v, bool) or not isinstance(v, numbers.Real) or not 0 < v < math.inf for v in fv):
                raise ValueError(f"feature_variances must be {Fd} finite numbers > 0 (one per observed feature), got {fv!r}")
            if self.config.outlier_share:
                raise ValueError("feature_variances apply to the Gaussian observation model; outlier_share must be 0")
        if not isinstance(self.config.encoder_context, bool):
            raise ValueError(f"encoder_context must be True or False, got {self.config.encoder_context!r}")
        C = self.context_dim
        self.encoder = mlp([W * Fd + C, *self.config.encoder_hidden, K * 2 * self.config.latent_dim + (K if K > 1 else 0)])
        if self.config.decoder == "identity":
            self.decoder = nn.Identity()
        else:
            self.decoder = mlp([self.config.latent_dim, *self.config.decoder_hidden, h])
        mean = torch.zeros(Fd) if feature_mean is None else torch.as_tensor(feature_mean, dtype=torch.float32)
        std = torch.ones(Fd) if feature_std is None else torch.as_tensor(feature_std, dtype=torch.float32)
        if mean.shape != (Fd,) or std.shape != (Fd,) or (std <= 0).any():
            raise ValueError(f"feature statistics must be ({Fd},) with positive std, got {tuple(mean.shape)} and {tuple(std.shape)}")
        self.register_buffer("feature_mean", mean)
        self.register_buffer("feature_std", std)
        if C:
            self.register_buffer("context_mean", torch.zeros(C))
            self.register_buffer("context_std", torch.ones(C))
        self.register_buffer("box_low", torch.as_tensor(scenario.hidden_low, dtype=torch.float32))
        self.register_buffer("box_high", torch.as_tensor(scenario.hidden_high, dtype=torch.float32))
        self._register_latent_prior()

    # -- the two networks ------------------------------------------------------------------
    def normalize(self, features: Tensor) -> Tensor:
        return (features - self.feature_mean.to(features)) / self.feature_std.to(features)

    @property
    def variances(self) -> Tensor:
        """The observation model's variance per feature ``(F,)``, normalized units
        (``feature_variances``, or ``likelihood_variance`` for every feature)."""
        c = self.config
        v = c.feature_variances or (c.likelihood_variance,) * self.scenario.feature_dim
        return torch.tensor(v, dtype=torch.float64)

    def negative_log_likelihood(self, err: Tensor) -> Tensor:
        """``-log p(y | theta)`` up to the constant of the Gaussian, ``(...)``, from the residuals
        ``err = normalize(y) - normalize(f(theta))`` ``(..., W, F)``: ``||err||^2 / (2 s^2)``, or
        with ``outlier_share = eps > 0`` the mixture's (``VAEConfig.outlier_share``), whose broad
        component carries ``D / 2 log(s_o^2 / s^2)`` more (``D = W F``) relative to that constant.
        With ``feature_variances``: ``sum_f ||err_f||^2 / (2 s_f^2)``."""
        c = self.config
        if c.feature_variances:
            return (err**2 / self.variances.to(err)).sum((-1, -2)) / 2
        if not c.outlier_share:
            return (err**2).sum((-1, -2)) / (2 * c.likelihood_variance)
        return -torch.logaddexp(*robust_log_components(err, c.likelihood_variance, c.outlier_share, c.outlier_variance))

    def observation_noise(self, shape: tuple[int, ...], generator: torch.Generator | None = None,
                          dtype: torch.dtype = torch.float64) -> Tensor:
        """Draws of the observation model's noise in normalized units for windows ``shape =
        (..., W, F)``: Gaussian of variance ``likelihood_variance``, or with ``outlier_share`` that
        share of windows (drawn per window) of variance ``outlier_variance``."""
        c = self.config
        noise = torch.randn(shape, generator=generator, dtype=dtype)
        if c.feature_variances:
            return self.variances.to(dtype).sqrt() * noise
        if not c.outlier_share:
            return math.sqrt(c.likelihood_variance) * noise
        broad = torch.rand(shape[:-2], generator=generator, dtype=dtype) < c.outlier_share
        scale = torch.where(broad, math.sqrt(c.outlier_variance), math.sqrt(c.likelihood_variance))
        return scale[..., None, None] * noise

    @property
    def known_indices(self) -> list[int]:
        """The parameter entries the robot knows (all but the hidden ones): the encoder's context."""
        hidden = set(self.scenario.hidden_indices)
        return [i for i in range(self.scenario.game.param_dim) if i not in hidden]

    @property
    def context_dim(self) -> int:
        """Entries of the encoder's context (``encoder_context``): the start state and the known
        parameters; 0 for a window-only encoder."""
        return self.scenario.state_dim + len(self.known_indices) if self.config.encoder_context else 0

    def _context_raw(self, before: Tensor, theta_known: Tensor) -> Tensor:
        n, p = self.scenario.state_dim, self.scenario.game.param_dim
        before, theta_known = torch.as_tensor(before), torch.as_tensor(theta_known)
        if before.ndim != 2 or before.shape[1] != n or theta_known.shape != (before.shape[0], p):
            raise ValueError(f"the encoder's context needs before (B, {n}) and theta_known (B, {p}), got "
                             f"{tuple(before.shape)} and {tuple(theta_known.shape)}")
        return torch.cat([before, theta_known[:, self.known_indices]], -1).to(torch.float32)

    def set_context_statistics(self, before: Tensor, theta_known: Tensor) -> None:
        """Set the context's normalization from training rows (their mean and standard deviation;
        constant entries get 1)."""
        if not self.context_dim:
            raise ValueError("this model's encoder sees the window only (encoder_context False): it has no context")
        c = self._context_raw(before, theta_known).double()
        std = c.std(0)
        self.context_mean.copy_(c.mean(0))
        self.context_std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def encode(self, windows: Tensor, before: Tensor | None = None,
               theta_known: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Mean and standard deviation ``(B, latent)`` of ``q(z | y)`` for windows ``(B, W, F)``
        (single-component posteriors; see ``encode_mixture``)."""
        if self.config.posterior_components != 1:
            raise ValueError(f"this model's posterior has {self.config.posterior_components} components: use encode_mixture")
        _, mu, std = self.encode_mixture(windows, before, theta_known)
        return mu[:, 0], std[:, 0]

    def encode_mixture(self, windows: Tensor, before: Tensor | None = None,
                       theta_known: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Log weights ``(B, K)`` and the components' means and standard deviations
        ``(B, K, latent)`` of ``q(z | y)`` for windows ``(B, W, F)`` (``K = 1``: weight 1).
        ``before (B, n)`` and ``theta_known (B, p)``, the windows' start states and known
        parameters, are required by an encoder with ``encoder_context`` and unused otherwise."""
        W, Fd = self.scenario.window, self.scenario.feature_dim
        if windows.shape[-2:] != (W, Fd):
            raise ValueError(f"windows must have shape (B, {W}, {Fd}), got {tuple(windows.shape)}")
        x = self.normalize(windows.to(self.feature_mean.dtype)).flatten(-2)
        if self.context_dim:
            if before is None or theta_known is None:
                raise ValueError("this model's encoder conditions on each window's start state and known parameters "
                                 "(encoder_context): pass before (B, n) and theta_known (B, p)")
            c = self._context_raw(before, theta_known).to(x.device)
            if c.shape[0] != x.shape[0]:
                raise ValueError(f"before and theta_known must have one row per window ({x.shape[0]}), got {c.shape[0]}")
            x = torch.cat([x, ((c - self.context_mean) / self.context_std).to(x.dtype)], -1)
        out = self.encoder(x)
        K, L = self.config.posterior_components, self.config.latent_dim
        if K == 1:
            log_w = out.new_zeros(out.shape[0], 1)
        else:
            log_w, out = torch.log_softmax(out[:, :K], -1), out[:, K:]
        mu, raw = out.reshape(out.shape[0], K, 2 * L).chunk(2, -1)
        return log_w, mu, F.softplus(raw) + self.config.std_floor

    def decode(self, z: Tensor) -> Tensor:
        """Hidden parameters ``(..., h)`` in the scenario's box from latents ``(..., latent)``."""
        return self.squash(self.decoder(z))

    def latent_of(self, theta_hidden: Tensor) -> Tensor:
        """The latent whose decoding is ``theta_hidden (..., h)``, strictly inside the box (an
        identity decoder only: an MLP decoder is not one to one). No gradient."""
        if self.config.decoder != "identity":
            raise ValueError(f"latent_of needs a one-to-one decoder (identity), this model's is {self.config.decoder!r}")
        u = 2 * (theta_hidden - self.box_low) / (self.box_high - self.box_low) - 1
        if not ((u > -1) & (u < 1)).all():
            raise ValueError("theta_hidden must lie strictly inside the box of hidden parameters")
        return torch.atanh(u)

    def squash(self, a: Tensor) -> Tensor:
        """The decoder's pre-activations ``a`` onto the box: ``low + (high - low) (tanh(a) + 1) / 2``."""
        return self.box_low + (self.box_high - self.box_low) * (torch.tanh(a) + 1) / 2

    def saturation_penalty(self, a: Tensor) -> Tensor:
        """``sum_j relu(|a_j| - bound)^2`` over the last axis (zeros without a bound)."""
        bound = self.config.preactivation_bound
        if not bound:
            return a.new_zeros(a.shape[:-1])
        return (F.relu(a.abs() - bound) ** 2).sum(-1)

    def sample_latent(self, mu: Tensor, std: Tensor, eps: Tensor | None = None, generator: torch.Generator | None = None) -> Tensor:
        if eps is None:
            eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        return mu + std * eps

    # -- the game layer ----------------------------------------------------------------------
    def predict(self, theta_hidden: Tensor, before: Tensor, theta_known: Tensor, warm_start: WarmStart | None = None,
                solver_options: SolverOptions | None = None, prediction: str | None = None) -> tuple[Tensor, GameSolution | Rollout]:
        """The game layer: ``observation_model.predict_window`` for this model's scenario, or with
        a closed-loop ``prediction`` its ``rollout_window`` (``warm_start`` unused; forward only).
        Either second result has ``converged (B,)``: whether the window is a prediction (with
        ``"closed_loop_braking"`` a rollout whose failed re-plans braked is one; its
        ``fallback_steps`` still count them). ``prediction``: another of ``PREDICTIONS`` than the
        configuration's, for this call (e.g. a cheaper one)."""
        prediction = self.config.prediction if prediction is None else prediction
        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
        if prediction in ("closed_loop", "closed_loop_braking"):
            y, report = rollout_window(self.scenario, theta_hidden, before, theta_known, solver_options)
            if prediction == "closed_loop_braking":
                report = report._replace(converged=torch.isfinite(y).flatten(1).all(-1))
            return y, report
        return predict_window(self.scenario, theta_hidden, before, theta_known, warm_start, solver_options,
                              self.config.prediction_horizon)

    def games_per_window(self) -> int:
        """Game solves per window of one ``elbo`` call: one per posterior component."""
        return self.config.posterior_components

    def elbo(self, windows: Tensor, before: Tensor, theta_known: Tensor, eps: Tensor | None = None,
             generator: torch.Generator | None = None, warm_start: WarmStart | None = None,
             solver_options: SolverOptions | None = None) -> ELBOTerms:
        """The loss of a batch (see the module docstring). With ``K > 1`` posterior components
        the games of the batch are ``B * K`` (window-major): ``warm_start`` and the returned
        solution have that many rows, ``eps`` may be ``(B, latent)`` (shared by the components)
        or ``(B, K, latent)``, and ``theta_hidden`` is ``(B, K, h)``."""
        if self.config.prediction != "open_loop":
            raise ValueError(f"the ELBO differentiates through the game layer; this model's prediction is "
                             f"{self.config.prediction!r} (forward only): fit its encoder with forward_kl")
        if self.config.posterior_components > 1:
            return self._mixture_elbo(windows, before, theta_known, eps, generator, warm_start, solver_options)
        mu, std = self.encode(windows, before, theta_known)
        z = self.sample_latent(mu, std, eps, generator)
        a = self.decoder(z)
        theta_h = self.squash(a)
        pred, sol = self.predict(theta_h, before, theta_known, warm_start, solver_options)
        err = self.normalize(pred) - self.normalize(windows.to(pred.dtype))
        recon = self.negative_log_likelihood(err)
        if self.config.latent_prior == "normal":
            kl = gaussian_kl(mu, std).sum(-1)
        else:  # no closed form: the one-sample estimate log q(z | y) - log p(z)
            log_q = (-0.5 * ((z - mu) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
            kl = log_q - self.log_prior(z)
        ok = sol.converged & torch.isfinite(recon)
        n = ok.sum().clamp(min=1)
        per = torch.where(ok, recon.to(kl.dtype) + self.config.kl_weight * kl + self.saturation_penalty(a), torch.zeros_like(kl))
        loss = per.sum() / n
        return ELBOTerms(loss, recon.detach(), kl.detach(), ok, theta_h.detach(), sol)

    def _reconstruct(self, z: Tensor, windows, before, theta_known, warm_start, solver_options):
        """Decode latents ``z (B, R, latent)`` (``R`` per window) and solve the ``B * R`` games
        (window-major): the pre-activations ``a`` and parameters ``theta_h (B, R, h)``, the
        reconstruction term ``(B, R)`` and the solution."""
        B, R = z.shape[:2]
        a = self.decoder(z)
        theta_h = self.squash(a)
        rep = lambda t: t.repeat_interleave(R, 0)  # noqa: E731
        pred, sol = self.predict(theta_h.reshape(B * R, -1), rep(before), rep(theta_known), warm_start, solver_options)
        err = self.normalize(pred) - self.normalize(rep(windows).to(pred.dtype))
        recon = self.negative_log_likelihood(err).view(B, R)
        return a, theta_h, recon, sol

    def _mixture_elbo(self, windows, before, theta_known, eps, generator, warm_start, solver_options) -> ELBOTerms:
        log_w, mu, std = self.encode_mixture(windows, before, theta_known)
        B, K, L = mu.shape
        if eps is None:
            eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        elif eps.ndim == 2:
            eps = eps[:, None].expand(B, K, L)
        z = mu + std * eps.to(mu)
        a, theta_h, recon, sol = self._reconstruct(z, windows, before, theta_known, warm_start, solver_options)
        kl = mixture_log_density(z, log_w, mu, std) - self.log_prior(z)  # (B, K)
        ok = (sol.converged.view(B, K) & torch.isfinite(recon)).all(-1)
        w = log_w.exp()
        per = (w * (torch.where(ok[:, None], recon, torch.zeros_like(recon)).to(kl.dtype) + self.config.kl_weight * kl
                    + self.saturation_penalty(a))).sum(-1)
        per = torch.where(ok, per, torch.zeros_like(per))
        loss = per.sum() / ok.sum().clamp(min=1)
        return ELBOTerms(loss, (w.detach() * recon.detach()).sum(-1), (w * kl).detach().sum(-1), ok, theta_h.detach(), sol)


def gaussian_kl(mu: Tensor, std: Tensor) -> Tensor:
    """``KL(N(mu, std^2) || N(0, 1))`` per element (per latent dimension of diagonal posteriors)."""
    return 0.5 * (mu**2 + std**2 - 1 - 2 * torch.log(std))
