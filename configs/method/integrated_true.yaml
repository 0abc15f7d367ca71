# Diagnostic: the simulator's exact Jacobian (isolates model error; not a method).
name: integrated_true
method: integrated
jacobian: "true"
