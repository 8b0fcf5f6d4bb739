"""Deft policies: controllers, policy search and the MuJoCo plants they improve.

Shape notation as in :mod:`sysid`: ``B`` batch, ``T`` time, ``Du`` input and
``Dy`` output dimension. So far: the plants (:mod:`policies.plants`), the PID law on an
augmented state (:mod:`policies.pid`) and the closed-form Gaussian expectations of the
policy search (:mod:`policies.cost`); the PILCO-PID loop and DD-OPG arrive with their issues.
"""
