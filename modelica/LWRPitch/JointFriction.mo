within LWRPitch;
function JointFriction "Viscous plus smooth Coulomb friction torque"
  input Real w(unit="rad/s") "relative angular velocity";
  input Real b(unit="N.m.s/rad") "viscous coefficient";
  input Real fc(unit="N.m") "Coulomb level";
  input Real w_eps(unit="rad/s") "velocity scale of the smooth sign";
  output Real tau(unit="N.m") "friction torque opposing w";
algorithm
  // tanh keeps the ODE smooth (no event) so fixed-step and variable-step
  // integrators agree; w_eps sets how sharp the Coulomb step is.
  tau := b*w + fc*tanh(w/w_eps);
end JointFriction;
