"""Continual learning on a deployed policy (the paper's §6.3): an actor that imports no JAX runs
the exported policy at the control rate against a plant and streams its transitions to a
learner, which trains with the project's SAC and publishes new weights; every process talks
over localhost sockets (pyzmq). ``wire`` is the message format, ``actor`` the device side,
``learner`` the workstation side; ``experiments.deploy_demo`` runs all three against a
simulated cart-pole (``experiments.plant``). Nothing here is imported by ``autosafe_jax``."""
