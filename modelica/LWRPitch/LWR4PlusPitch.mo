within LWRPitch;
model LWR4PlusPitch "KUKA LWR4+ planar vertical pitch: rigid A2, A3, compliant wrist A5 (eq. (5), (6), (15))"
  // Numbers: kinematics from the LWR4+ DH table (d3 = 0.40 m, d5 = 0.39 m,
  // d7 = 0.078 m, shoulder 0.3105 m above the base); masses from the CAD-style
  // kuka-isir/rtt_lwr description, lumped per moving segment; rotor inertias
  // from Jubien, Gautier, Janot 2014; segment 3 without the ball, the payload m_tip; see the documentation.
  extends PlanarChain(
    n = 3,
    z0 = 0.3105,
    l = {0.40, 0.39, 0.178},
    m = {4.606, 3.904, 1.859 - 0.057},
    c = {0.2, 0.17319, (1.859*0.02378 - 0.057*0.178)/(1.859 - 0.057)},
    I = {0.0935, 0.0756, 0.0077 + 1.859*0.02378^2 - 0.057*0.178^2
      - (1.859*0.02378 - 0.057*0.178)^2/(1.859 - 0.057)},
    m_tip = 0.057);
  parameter Real Jr1(unit="kg.m2", min=0) = 2.0 "A2 rotor inertia reflected to the link side";
  parameter Real Jr2(unit="kg.m2", min=0) = 1.9 "A3 rotor inertia reflected to the link side";
  parameter Real b1(unit="N.m.s/rad", min=0) = 0.0 "A2 viscous friction";
  parameter Real b2(unit="N.m.s/rad", min=0) = 0.0 "A3 viscous friction";
  parameter Real fc1(unit="N.m", min=0) = 0.0 "A2 Coulomb friction";
  parameter Real fc2(unit="N.m", min=0) = 0.0 "A3 Coulomb friction";
  parameter Real w_eps(unit="rad/s", min=1e-9) = 0.01 "velocity scale of A2's and A3's smooth Coulomb sign (positive: it divides; A5's is wrist.w_eps)";
  ElasticJoint wrist(Ks = 700.0, J = 0.39, tau_m = tau3, q_link = q3) "compliant A5";
  input Real tau1(unit="N.m") "A2 motor torque";
  input Real tau2(unit="N.m") "A3 motor torque";
  input Real tau3(unit="N.m") "A5 motor torque";
  output Real q1(unit="rad") "A2 joint angle from the horizontal";
  output Real q2(unit="rad") "A3 joint angle";
  output Real q3(unit="rad") "A5 link-side joint angle";
  output Real dq1(unit="rad/s") "A2 joint velocity";
  output Real dq2(unit="rad/s") "A3 joint velocity";
  output Real dq3(unit="rad/s") "A5 link-side joint velocity";
  output Real delta3(unit="rad") "A5 motor angle";
  output Real ddelta3(unit="rad/s") "A5 motor velocity";
  output Real tau_s3(unit="N.m") "A5 spring torque Ks*(delta3 - q3)";
  output Real x(unit="m") "ball holder position, horizontal (eq. (15))";
  output Real z(unit="m") "ball holder height above the floor (eq. (15))";
  output Real xd(unit="m/s") "ball holder velocity, horizontal";
  output Real zd(unit="m/s") "ball holder velocity, vertical";
equation
  tau_j[1] = tau1 - Jr1*der(dq[1]) - JointFriction(dq[1], b1, fc1, w_eps);
  tau_j[2] = tau2 - Jr2*der(dq[2]) - JointFriction(dq[2], b2, fc2, w_eps);
  tau_j[3] = wrist.tau_s;
  q1 = q[1];
  q2 = q[2];
  q3 = q[3];
  dq1 = dq[1];
  dq2 = dq[2];
  dq3 = dq[3];
  delta3 = wrist.delta;
  ddelta3 = wrist.ddelta;
  tau_s3 = wrist.tau_s;
  x = ox[n+1];
  z = oz[n+1];
  xd = vx[n+1];
  zd = vz[n+1];
  annotation(
    experiment(StartTime = 0.0, StopTime = 2.0, Tolerance = 1e-8, Interval = 0.001),
    Documentation(info = "<html>
<p>Planar vertical pitch of the KUKA LWR4+ (Kolyubin and Shiriaev, section IV):
A1, E1, A4, A6 held, A2 (q1) and A3 (q2) rigid, A5 (q3) compliant with motor
angle delta3. States: q[1..3], dq[1..3], wrist.delta, wrist.ddelta.</p>
<p>Sources of the default numbers (the paper's appendix is not available):</p>
<ul>
<li>Link lengths l = 0.40, 0.39 m from the LWR4+ DH table (d3, d5); the last
segment is 0.078 m (A5 to flange, d7) plus a 0.10 m ball holder = 0.178 m.
Shoulder height z0 = 0.3105 m (d1).</li>
<li>Masses from the CAD-style kuka-isir/rtt_lwr description, lumped per moving
segment: segment 1 = link2 + link3 (2 x 2.303 kg), segment 2 = link4 + link5
(2.303 + 1.601 kg), segment 3 with the ball = link6 + link7 + holder (0.2 kg,
estimate) + ball (0.057 kg tennis ball) = 1.859 kg. Segments 1 and 2: centres
of mass from the links' published CoM offset 0.0737 m along the arm axis,
inertias by the parallel-axis theorem plus an estimated own inertia (0.01 kg m2
per link). Segment 3 (0.02378 m, 0.0077 kg m2 with the ball) is a smaller
estimate whose derivation the first version did not record: it agrees with
point masses at A5 (link6), 0.078 m (link7), 0.128 m (holder) and 0.178 m
(ball), to 0.1 % for the centre of mass, plus about 0.003 kg m2 own inertia of
link6.</li>
<li>The ball is the payload m_tip = 0.057 kg, a point mass at the tool point
(0.178 m from A5), which leaves at the release (the planner's braking and the
co-simulation set it to 0 there). Segment 3 without it: 1.802 kg, its centre of
mass and inertia split exactly from those of the segment with the ball
(1.859 kg, 0.02378 m, 0.0077 kg m2), so that the two together are that segment.</li>
<li>Rotor inertias reflected to the link side: Jubien, Gautier, Janot 2014
(A3: 1.9, A5: 0.39 kg m2; A2 taken equal to the neighbouring E1 value 2.0).</li>
<li>Friction: zero by default (the paper assumes it compensated); the
identified values of Jubien et al. are used by the co-simulation's realistic
scenario by setting b1, fc1, b2, fc2, wrist.b, wrist.fc.</li>
<li>Ks = 700 N.m/rad puts the elastic mode near 45 Hz; the planner chooses
its own Ks.</li>
</ul>
</html>"));
end LWR4PlusPitch;
