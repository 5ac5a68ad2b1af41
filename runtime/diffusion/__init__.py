"""EDM sampling: the sigma schedule and samplers, the preconditioned denoiser, frame windows."""
