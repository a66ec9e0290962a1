"""The stages that measure: the estimator online (``estimator_eval``), around gaps
(``gap_eval``), by nuisance (``error_budget``); the agents against baseline controllers
(``dqn_eval``) and in the closed loop (``closed_loop``). ``phase_rl.trainers`` holds the
stages that train."""
