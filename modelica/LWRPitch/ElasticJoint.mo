within LWRPitch;
model ElasticJoint "Motor of inertia J driving a link through a linear torsional spring Ks (eq. (5))"
  parameter Real Ks(unit="N.m/rad", min=0) = 700.0 "spring stiffness";
  parameter Real J(unit="kg.m2", min=0) = 0.39 "motor inertia reflected to the link side";
  parameter Real b(unit="N.m.s/rad", min=0) = 0.0 "motor-side viscous friction";
  parameter Real fc(unit="N.m", min=0) = 0.0 "motor-side Coulomb friction";
  parameter Real w_eps(unit="rad/s", min=1e-9) = 0.01 "velocity scale of the smooth Coulomb sign (positive: it divides)";
  input Real tau_m(unit="N.m") "motor torque (an input: bound where the joint is declared, e.g. wrist(tau_m = tau3))";
  input Real q_link(unit="rad") "link-side joint angle (an input: bound where the joint is declared, e.g. wrist(q_link = q3))";
  Real delta(unit="rad", fixed=true) "motor angle";
  Real ddelta(unit="rad/s", fixed=true) "motor velocity";
  Real tau_s(unit="N.m") "spring torque Ks*(delta - q_link), applied to the link";
equation
  der(delta) = ddelta;
  tau_s = Ks*(delta - q_link);
  J*der(ddelta) = tau_m - tau_s - JointFriction(ddelta, b, fc, w_eps);
end ElasticJoint;
