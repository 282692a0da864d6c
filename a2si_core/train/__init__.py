"""Training and evaluation of A2SI: circle losses (``losses``), ``a2si-train`` (``train``: loop,
tri-stage schedule driving, exact resume, DDP, export) and ``a2si-eval`` (``evaluate``)."""
