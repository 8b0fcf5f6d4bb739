"""Deft policies: controllers, policy search and the MuJoCo plants they improve.

Shape notation as in :mod:`sysid`: ``B`` batch, ``T`` time, ``Du`` input and
``Dy`` output dimension; DD-OPG adds ``N`` trajectories, ``J`` policies, ``P`` flat policy
parameters, ``Ds`` observation dimension. PILCO-PID: the plants (:mod:`policies.plants`),
the PID law on an augmented state (:mod:`policies.pid`), the closed-form expectations
(:mod:`policies.cost`), the propagation and loop (:mod:`policies.pilco_pid`). DD-OPG: the
benchmark environments (:mod:`policies.environments`), the surrogate return model
(:mod:`policies.surrogate`), the trajectory buffer, the learner (:mod:`policies.ddopg`) and
the REINFORCE and PPO baselines.
"""
