# Measurement noise std 0.03 dm per coordinate.
levels: [0.03]
labels: [medium]
