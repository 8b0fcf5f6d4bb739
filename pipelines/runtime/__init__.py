"""How Deft runs on one machine: embedded paths and Prefect defaults, the local Prefect
server, the processes it starts and how they end, and files written whole or not at all.
"""
