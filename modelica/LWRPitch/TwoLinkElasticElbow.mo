within LWRPitch;
model TwoLinkElasticElbow "Two-link arm with an actuated shoulder and an elastic elbow (refs. [11], [12] of the paper)"
  extends PlanarChain(
    n = 2,
    z0 = 1.0,
    l = {0.35, 0.40},
    m = {2.0, 1.0},
    c = {0.175, 0.25},
    I = {0.02, 0.015});
  ElasticJoint elbow(Ks = 150.0, J = 0.05, tau_m = tau2, q_link = q2) "elastic elbow";
  input Real tau1(unit="N.m") "shoulder torque";
  input Real tau2(unit="N.m") "elbow motor torque";
  output Real q1(unit="rad") "shoulder angle from the horizontal";
  output Real q2(unit="rad") "elbow link-side angle";
  output Real dq1(unit="rad/s") "shoulder velocity";
  output Real dq2(unit="rad/s") "elbow link-side velocity";
  output Real delta2(unit="rad") "elbow motor angle";
  output Real ddelta2(unit="rad/s") "elbow motor velocity";
  output Real tau_s2(unit="N.m") "elbow spring torque";
  output Real x(unit="m") "hand position, horizontal";
  output Real z(unit="m") "hand height";
  output Real xd(unit="m/s") "hand velocity, horizontal";
  output Real zd(unit="m/s") "hand velocity, vertical";
equation
  tau_j[1] = tau1;
  tau_j[2] = elbow.tau_s;
  q1 = q[1];
  q2 = q[2];
  dq1 = dq[1];
  dq2 = dq[2];
  delta2 = elbow.delta;
  ddelta2 = elbow.ddelta;
  tau_s2 = elbow.tau_s;
  x = ox[n+1];
  z = oz[n+1];
  xd = vx[n+1];
  zd = vz[n+1];
  annotation(experiment(StartTime = 0.0, StopTime = 2.0, Tolerance = 1e-8, Interval = 0.001));
end TwoLinkElasticElbow;
