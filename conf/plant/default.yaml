# The workspace box of Table II (m) and the image sensor noise (off by default).
box_lo: [-0.3, 0.3, 0.0]
box_hi: [0.3, 0.8, 0.5]
noise_px: 0.0
round_px: false
