# The plant rendered by a robot simulator (vmc_torch.render, the [sim] extra: pybullet): the URDF in
# pybullet, an LED sphere on a link fixed at led_offset (m, in the end link's frame) from the end
# link, both cameras of the rig rendered by ER_TINY_RENDERER, the LED's pixel measured in the
# images (segmentation mask centroid, the rig's kappa1 applied to it). Select with `plant=rendered`
# (training renders every look: slow, its cost is printed first). The LED 3 cm beyond the
# PowerCube's tool clears its 1.5 cm tool sphere; for the KUKA iiwa use plant.led_offset=[0,0,0.07]
# (end link lbr_iiwa_link_7), for the Franka Panda [0,0,0.03] (panda_grasptarget).
# A network for deploy=rendered is trained on the analytic plant with the same led_offset
# (`plant.led_offset=[0,0,0.03]` with plant=default): its end point is then the LED.
box_lo: [-0.3, 0.3, 0.0]
box_hi: [0.3, 0.8, 0.5]
noise_px: 0.0  # the images are the sensor
round_px: false
led_offset: [0.0, 0.0, 0.03]
kind: rendered
render:
  led_radius: 0.01     # m
  min_fill: 0.7        # seen in an image: at least this share of an unoccluded LED's pixels, off the edges
  control: kinematic   # kinematic (joints set) | position (motors under gravity: achieved != commanded)
  gravity: 9.81        # m/s^2, control=position
  position_gain: 0.03  # control=position: pybullet POSITION_CONTROL gain
  max_force: 200.0     # N m, control=position
  settle_steps: 240    # control=position: 1/240 s simulation steps after each command
