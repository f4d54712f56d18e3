"""Beliefs over hidden game parameters.

- ``vae.StructuredVAE``: encoder, decoder and the game solver as the decoder's last layer;
- ``vae_config.VAEConfig``: its configuration (sizes, losses, decoder, prior, prediction, encoder inputs);
- ``train``: training from unlabeled windows (CLI: ``python -m bayes_inverse.inference.training.train``);
- ``belief.Belief``: prior and posterior samples, k-means clusters, MAP;
- ``mle.MLEstimator``: the MLE inverse-game baselines (R-MLE, BP-MLE);
- ``checkpoints``: saving, loading and the shipped models.
"""
from .checkpoints import load_model, load_pretrained, save_model
from .vae import DEFAULT_CONFIGS, ELBOTerms, StructuredVAE, VAEConfig

__all__ = ["DEFAULT_CONFIGS", "ELBOTerms", "StructuredVAE", "VAEConfig", "load_model", "load_pretrained", "save_model"]
