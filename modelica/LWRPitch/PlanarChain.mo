within LWRPitch;
partial model PlanarChain "n-link planar chain in a vertical plane, recursive Newton-Euler"
  parameter Integer n = 2 "number of links";
  parameter Real g(unit="m/s2", min=0) = 9.81 "gravity, acting along -z";
  parameter Real z0(unit="m") = 0.0 "height of the first joint above the floor (h + l0 of eq. (15))";
  parameter Real l[n](each unit="m", each min=0) "joint-to-joint link lengths; the last one ends at the tool point";
  parameter Real m[n](each unit="kg", each min=0) "link masses";
  parameter Real c[n](each unit="m") "centre of mass of link k along the link from joint k";
  parameter Real I[n](each unit="kg.m2", each min=0) "link inertia about its centre of mass, normal to the plane";
  parameter Real m_tip(unit="kg", min=0) = 0.0 "point mass carried at the tool point, a payload that may leave (a thrown ball): a parameter, constant in a Modelica simulation; the exported FMUs declare it tunable, and the co-simulation sets it to 0 at the release";
  Real q[n](each unit="rad", each fixed=true) "joint angles (q1 from the horizontal, the others relative)";
  Real dq[n](each unit="rad/s", each fixed=true) "joint velocities";
  Real tau_j[n](each unit="N.m") "torque that link k-1 applies to link k through joint k";
protected
  Real ph[n](each unit="rad") "absolute link angles";
  Real w[n](each unit="rad/s") "absolute link angular velocities";
  Real dw[n](each unit="rad/s2") "absolute link angular accelerations";
  Real ox[n+1](each unit="m") "joint positions (ox[n+1] is the tool point)";
  Real oz[n+1](each unit="m");
  Real vx[n+1](each unit="m/s") "joint velocities";
  Real vz[n+1](each unit="m/s");
  Real ax[n+1](each unit="m/s2") "joint accelerations";
  Real az[n+1](each unit="m/s2");
  Real fx[n+1](each unit="N") "force that link k-1 applies to link k at joint k (fx[n+1]: link n to the payload m_tip)";
  Real fz[n+1](each unit="N");
  Real tj[n+1](each unit="N.m") "joint torques padded with tj[n+1] = 0";
equation
  der(q) = dq;
  ph[1] = q[1];
  w[1] = dq[1];
  dw[1] = der(dq[1]);
  for k in 2:n loop
    ph[k] = ph[k-1] + q[k];
    w[k] = w[k-1] + dq[k];
    dw[k] = dw[k-1] + der(dq[k]);
  end for;
  // forward recursion: kinematics of the joints
  ox[1] = 0;
  oz[1] = z0;
  vx[1] = 0;
  vz[1] = 0;
  ax[1] = 0;
  az[1] = 0;
  for k in 1:n loop
    ox[k+1] = ox[k] + l[k]*cos(ph[k]);
    oz[k+1] = oz[k] + l[k]*sin(ph[k]);
    vx[k+1] = vx[k] - l[k]*sin(ph[k])*w[k];
    vz[k+1] = vz[k] + l[k]*cos(ph[k])*w[k];
    ax[k+1] = ax[k] - l[k]*(sin(ph[k])*dw[k] + cos(ph[k])*w[k]^2);
    az[k+1] = az[k] + l[k]*(cos(ph[k])*dw[k] - sin(ph[k])*w[k]^2);
  end for;
  // backward recursion: Newton's law of link k at its centre of mass, and
  // Euler's law about joint k (moments of gravity-compensated inertia forces)
  // the payload: a point mass at the tool point, moved by the last link (no torque on a point)
  fx[n+1] = m_tip*ax[n+1];
  fz[n+1] = m_tip*(az[n+1] + g);
  tj[n+1] = 0;
  for k in 1:n loop
    fx[k] = fx[k+1] + m[k]*(ax[k] - c[k]*(sin(ph[k])*dw[k] + cos(ph[k])*w[k]^2));
    fz[k] = fz[k+1] + m[k]*(az[k] + c[k]*(cos(ph[k])*dw[k] - sin(ph[k])*w[k]^2) + g);
    tj[k] = tj[k+1] + I[k]*dw[k]
      + c[k]*(cos(ph[k])*(fz[k] - fz[k+1]) - sin(ph[k])*(fx[k] - fx[k+1]))
      + l[k]*(cos(ph[k])*fz[k+1] - sin(ph[k])*fx[k+1]);
    tj[k] = tau_j[k];
  end for;
end PlanarChain;
