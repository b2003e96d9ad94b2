"""Ground truth: photos rendered through water by Cycles (cycles, simulate: need bpy) or analytically
(analytic: no bpy), and the simulated survey they show."""
