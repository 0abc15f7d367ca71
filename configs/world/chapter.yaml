# @package experiment.world
# The chapter's world (drive-design.md): every seed drives the scenario's layouts and textures;
# a seed changes only the teacher's noise process and the start pose. The default of
# experiment=drive. Run: jlearn experiment=drive world=chapter
world: chapter
