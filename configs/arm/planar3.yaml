# Planar 3-joint arm, links 3.0/2.5/2.0 dm, joint 1 wrapped, joints 2-3 unlimited.
name: planar3
limits: null
