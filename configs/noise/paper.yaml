# The chapter's three levels: sigma/6, sigma, 2 sigma (sigma = 0.03 dm, 0.2 % of the reach diameter).
levels: [0.005, 0.03, 0.06]
labels: [low, medium, high]
