"""The posterior of one sensor's parameters: priors, the likelihood, the problem the sampler and
the Laplace approximation share, the emcee ensemble, the model checks, and the ArviZ summary.

May import the base modules and the solvers of :mod:`bayescal.fitting` (``ols``, ``nlls``,
``geometric``); never ``fitting.sensor``, ``pair``, ``fleet``, ``device`` or ``cli``.
"""
