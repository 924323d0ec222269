within;
package LWRPitch "Planar vertical ball pitch of compliant serial manipulators (Kolyubin and Shiriaev)"
  annotation(Documentation(info="<html>
<p>Elastic-joint planar chains for the longest-pitch planner, after
Kolyubin and Shiriaev, <i>Planning Longest Pitch Trajectories for Compliant
Serial Manipulators</i>, eq. (5), (6) and (15).</p>
<ul>
<li><code>PlanarChain</code>: rigid-body dynamics of an n-link planar chain in a
vertical plane (recursive Newton-Euler, one for-loop per recursion).</li>
<li><code>ElasticJoint</code>: a linear torsional spring Ks between the link
and a motor of inertia J (eq. (5)), with motor friction.</li>
<li><code>LWR4PlusPitch</code>: KUKA LWR4+ with rigid A2, A3 and compliant A5.</li>
<li><code>TwoLinkElasticElbow</code>: a two-link arm with an elastic elbow
(the paper's refs. [11], [12]), built from the same pieces.</li>
</ul>
<p>Conventions (the paper's Fig. 1 and eq. (15)): x horizontal along the
pitch direction, z up; q1 is the angle of the first link from the horizontal,
q2, q3 are relative angles; the first joint sits at height h + l0 above the
floor.</p>
</html>"));
end LWRPitch;
