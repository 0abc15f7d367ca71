# Measurement noise std 0.005 dm per coordinate.
levels: [0.005]
labels: [low]
