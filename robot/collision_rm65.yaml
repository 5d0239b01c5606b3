# Collision geometry of the RM65-6F with the ultrasound probe holder and the D435i.
# Each capsule is a segment a-b (metres) in the frame of one link plus a radius (metres).
# frame: 0 = base, 1..6 = link i of the modified DH table (6 = flange), or "probe" = the
# probe tip frame (+z into the body). Radii include the housing; they are deliberately a
# few mm generous. The probe head (the last 70 mm before the tip, which touches the skin by
# design) is not among `capsules`: the IK, the contact pose and the straight descent/retreat
# except it. It is in `transit_capsules`, which the joint moves (transits, the move back to
# the start) check as well: they keep the margin with it, except next to an approach pose,
# where it may come as close as that pose itself has it.
# The head is a curvilinear abdominal probe: a 60 x 30 mm housing over a 60 x 20 mm face whose
# array (along the probe frame's x axis) lies on a 50 mm radius through the tip. No capsule may
# reach past the tip plane (a capsule's round end there would touch the skin at the stand-off):
# the housing is two capsules along x, the face two capsules from one radius above the tip out
# along the arc (within about 1 mm of it out to 28 mm from the axis). Another probe: change these (a point-like
# probe: keep only a housing a radius above the tip).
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
  - {name: probe_housing, kind: tool,  frame: probe, a: [-0.015, 0, -0.050], b: [0.015, 0, -0.050], radius: 0.015}
  - {name: probe_neck,  kind: tool,   frame: probe, a: [-0.015, 0, -0.030], b: [0.015, 0, -0.030], radius: 0.015}
  - {name: probe_face_a, kind: tool,  frame: probe, a: [0, 0, -0.010], b: [-0.020, 0, -0.0141], radius: 0.010}
  - {name: probe_face_b, kind: tool,  frame: probe, a: [0, 0, -0.010], b: [0.020, 0, -0.0141], radius: 0.010}
