"""nuplan_pidimt: the Pi-DiMT planner (physics-informed Diffusion Mamba Transformer) as a nuPlan plugin.

Package map:
    config       typed configuration dataclasses and named presets
    schema       the batch schema shared by feature builder, cache, model and planner
    model/       the network (Mixer encoders, fusion encoder, DiMT decoder, Mamba, hybrid MoE)
    diffusion/   VP-SDE, training objective, DPM-Solver++
    physics/     Port-Hamiltonian guidance (PHNN)
    postprocess/ plan post-processing: collision constraint, speed smoothing, carriageway projection
    inference    sample_plans: the planning call (encoder, DPM-Solver++, PHNN, post-processing)
    features/    devkit-free vectorisation of a scene into the batch schema
    refine/      devkit-free PDM-style rule refinement
    synth/       synthetic nuPlan-format scenario generator
    training/    feature caching and training
    nuplan/      the only sub-package that imports nuplan-devkit (planner, feature extraction, CLI, submission)
    viz/         pictures of simulated scenarios and control plots
"""
__version__ = "0.1.0"
