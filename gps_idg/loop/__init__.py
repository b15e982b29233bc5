"""The loop: GPS iterations and the brittleness adversary, over the maths of gps_idg.maths.

configs (settings, light) -> gps (GPS) and adversary (Adversary), built of controllers (dynamics
fit, step size, C-step), expansion (the cost model), faults, disturbance, metrics and state
(docs/architecture.md)."""
