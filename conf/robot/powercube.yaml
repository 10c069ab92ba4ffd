# The 7-DOF PowerCube of Table I (D-H, Spong convention) with the limits of Table II.
# joints 1-6 are learned, joint 7 is held at 0 (paper §2.4).
urdf: powercube.urdf
end_link: tool
learned_joints: null
