"""Training of the structured VAE: the ELBO from unlabeled windows (``train``, the command
``bayes-inverse-train``), the forward-KL (sleep-phase) encoder for a fixed generative model
(``forward_kl``) and its simulations kept on disk in shards (``sleep_simulations``).

It builds on the run-time model (``bayes_inverse.inference``); nothing at run time imports it.
"""
