"""The models MILO plans in, each with its uncertainty sigma (chapters "KNR", "GP" and "The practical
algorithm"): ``knr`` (kernel nonlinear regulators), ``gp`` (exact and random-feature Gaussian
processes), ``ensemble`` (the vectorised dynamics ensemble, its fit and files), ``precision`` (the
ensemble fit's dtype and master-weight optimisers), ``coverage`` (relative condition number and
the exact Gaussian calibration check)."""
