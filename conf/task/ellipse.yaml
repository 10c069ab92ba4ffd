# §5.3.3, Eq. (35): x = 0.2 sin t, y = 0.5 + 0.2 cos t, z = 5/6 (x + 0.3), 628 points
name: ellipse
n_points: 628
