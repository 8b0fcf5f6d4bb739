"""Deft policies: controllers, policy search and the MuJoCo plants they improve.

Shape notation as in :mod:`sysid`: ``B`` batch, ``T`` time, ``Du`` input and
``Dy`` output dimension. The controllers (PILCO-PID, DD-OPG) arrive with their
issues; this package holds no code yet.
"""
