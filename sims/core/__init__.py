"""The core of ``sims``, shared by every suite and importing none: drivers and their
protocol, the one closed loop (``run_episode``), fault and divergence counting, episode
recording, one tracked control step, rendering and video."""
