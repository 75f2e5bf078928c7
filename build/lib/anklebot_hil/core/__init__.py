"""Pure core: the paper's model (Eqs. 3-4), controller (Eq. 1), trajectories (Eq. 2), the record."""
