# Collision geometry of the RM65-6F with the ultrasound probe holder and the D435i.
# Each capsule is a segment a-b (metres) in the frame of one link plus a radius (metres).
# frame: 0 = base, 1..6 = link i of the modified DH table (6 = flange), or "probe" = the
# probe tip frame (+z into the body). Radii include the housing; they are deliberately a
# few mm generous. The probe head (the last 70 mm before the tip, which touches the skin by
# design) is not among `capsules`: the IK, the contact pose and the straight descent/retreat
# except it. It is in `transit_capsules`, which the joint moves (transits, the move back to
# the start) check as well: they keep the margin with it, except next to an approach pose,
# where it may come as close as that pose itself has it (the stand-off minus its radius).
model: RM65-6F
margin_m: 0.020
capsules:
  - {name: base,        kind: link,   frame: 0, a: [0, 0, 0.0],    b: [0, 0, 0.17],    radius: 0.065}
  - {name: shoulder,    kind: link,   frame: 2, a: [0, 0, -0.065], b: [0, 0, 0.065],   radius: 0.055}
  - {name: upper_arm,   kind: link,   frame: 2, a: [0, 0, 0],      b: [0.256, 0, 0],   radius: 0.045}
  - {name: elbow,       kind: link,   frame: 3, a: [0, 0, -0.055], b: [0, 0, 0.055],   radius: 0.045}
  - {name: forearm,     kind: link,   frame: 3, a: [0, 0, 0],      b: [0, -0.21, 0],   radius: 0.040}
  - {name: wrist,       kind: link,   frame: 5, a: [0, 0, 0],      b: [0, -0.11, 0],   radius: 0.042}
  - {name: flange,      kind: link,   frame: 6, a: [0, 0, -0.065], b: [0, 0, 0],       radius: 0.042}
  - {name: camera,      kind: camera, frame: 6, a: [-0.045, -0.075, 0.030], b: [0.045, -0.075, 0.030], radius: 0.022}
  - {name: probe_body,  kind: tool,   frame: probe, a: [0, 0, -0.160], b: [0, 0, -0.070], radius: 0.030}
transit_capsules:
  - {name: probe_head,  kind: tool,   frame: probe, a: [0, 0, -0.070], b: [0, 0, 0.0],     radius: 0.030}
