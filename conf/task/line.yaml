# §5.3.2, Eq. (34): y = 5/6 x + 11/20, z = 5/6 (x + 0.3), -0.3 <= x <= 0.3 m, 600 points
name: line
n_points: 600
