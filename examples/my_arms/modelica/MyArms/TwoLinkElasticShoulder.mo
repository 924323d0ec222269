within MyArms;
model TwoLinkElasticShoulder "Two-link arm with an elastic shoulder and a rigid elbow (illustrative numbers)"
  // The shipped building blocks, read from the project's modelica/ as a library: the planar chain of eq. (5)-(6)
  // and (15), and the elastic joint (a motor behind a spring).
  extends LWRPitch.PlanarChain(n = 2, z0 = 1.0, l = {0.35, 0.40}, m = {2.0, 1.0}, c = {0.175, 0.25},
    I = {0.02, 0.015});
  parameter Real Jr2(unit="kg.m2", min=0) = 0.05 "elbow rotor inertia";
  LWRPitch.ElasticJoint shoulder(Ks = 150.0, J = 0.2, tau_m = tau1, q_link = q1) "elastic shoulder";
  input Real tau1(unit="N.m") "shoulder motor torque";
  input Real tau2(unit="N.m") "elbow torque";
  output Real q1(unit="rad") "shoulder link-side angle";
  output Real q2(unit="rad") "elbow angle";
  output Real dq1(unit="rad/s") "shoulder velocity";
  output Real dq2(unit="rad/s") "elbow velocity";
  output Real delta1(unit="rad") "shoulder motor angle";
  output Real ddelta1(unit="rad/s") "shoulder motor velocity";
  output Real tau_s1(unit="N.m") "shoulder spring torque";
  output Real x(unit="m") "hand position, horizontal";
  output Real z(unit="m") "hand height";
  output Real xd(unit="m/s") "hand velocity, horizontal";
  output Real zd(unit="m/s") "hand velocity, vertical";
equation
  tau_j[1] = shoulder.tau_s;
  tau_j[2] = tau2 - Jr2*der(dq[2]);
  q1 = q[1];
  q2 = q[2];
  dq1 = dq[1];
  dq2 = dq[2];
  delta1 = shoulder.delta;
  ddelta1 = shoulder.ddelta;
  tau_s1 = shoulder.tau_s;
  x = ox[n+1];
  z = oz[n+1];
  xd = vx[n+1];
  zd = vz[n+1];
end TwoLinkElasticShoulder;
