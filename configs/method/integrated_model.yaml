# The integrated method as the chapter writes it: model Jacobians only.
name: integrated_model
method: integrated
jacobian: model
