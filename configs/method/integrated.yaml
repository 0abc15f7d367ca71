# The chapter's integrated method with jlearn's hybrid Jacobian (model, then one FD estimate).
name: integrated
method: integrated
jacobian: hybrid
