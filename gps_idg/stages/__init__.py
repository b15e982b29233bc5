"""The stages of an experiment (`gps_idg.experiment` runs them in order): gps (train with
`gps_idg.loop.gps.GPS`), robustness (the gamma sweep of the brittleness adversary) and trajopt
(youBot iLQG / iDG). Each writes its files in the run directory and returns its section of
results.json (docs/architecture.md)."""
