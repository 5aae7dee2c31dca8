"""Algorithm 2, the practical MILO loop (chapter "The practical algorithm"): ``penalties`` (b(s, a)),
``mmd`` (random features, the closed-form discriminator, the cost), ``npg`` (the Gaussian policy,
GAE, the natural-gradient step), ``rollouts`` (model environments and batched rollouts), ``bc``
(behaviour cloning) and ``milo`` (the loop, with checkpoint and resume)."""
