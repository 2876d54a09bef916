"""Episodes and trajectories on disk: VLN-CE episode files (``vlnce``), LeRobot v2.1 /
InternData-N1 trajectories (``lerobot``), the embedded scene specs (``scenes``), the reader
that joins them (``reader``) and demonstration budgets (``budgets``)."""
