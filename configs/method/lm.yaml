# Levenberg-Marquardt with forward-difference Jacobians, nothing learnt (baseline).
name: lm
method: lm
