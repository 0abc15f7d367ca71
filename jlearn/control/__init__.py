"""Control: the solvers a protocol drives one step at a time. `lm` (Levenberg-Marquardt as
state transforms) and `ik` (the damped least-squares oracle of the pose experiment, with the
arm's true Jacobian)."""
