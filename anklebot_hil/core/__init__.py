"""Pure core: the paper's model (Eqs. 3-4) and its parameters, controller (Eq. 1), trajectories (Eq. 2),
the protocol of use (modes, users, experiments), the loop's rate, the record. Imports nothing outside core."""
