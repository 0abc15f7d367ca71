# Measurement noise std 0.06 dm per coordinate.
levels: [0.06]
labels: [high]
