# @package experiment.world
# One world per seed drawn from ranges (jlearn.worlds.drive.worlds.WorldRanges; each range is
# experiment.world.<field>, e.g. experiment.world.lane_width=[0.4,0.5]): track layout from a
# family of rectilinear circuits (corner count, straights, lane width), ground and road looks,
# marker kinds and spacing, lighting and contrast, camera height and pitch jitter, teacher noise
# and start pose; the changed-markers and changed-road phases draw another marker kind and
# another circuit of the seed.
# Run (the 100-seed study): jlearn experiment=drive world=random experiment.seeds=100 sweep_name=seeds_100
world: random
