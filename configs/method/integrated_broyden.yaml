# Integrated with Broyden rank-1 updates of J, seeded with pinv(G).
name: integrated_broyden
method: integrated
jacobian: broyden
