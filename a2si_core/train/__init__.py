"""Training and evaluation of A2SI: circle losses (``losses``), GT targets and matching losses
(``targets``), the training configuration and its flags (``config``), cloud augmentation
(``augment``), DDP helpers (``distributed``), per-step seeds and RNG state (``rng``), checkpoint
export (``export``), ``a2si-train`` (``train``: the Trainer, tri-stage schedule driving, exact
resume) and ``a2si-eval`` (``evaluate``)."""
