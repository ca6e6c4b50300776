"""Delay estimation at the operator station: what the station observes of the link (`link`), continuous
sessions of it (`episodes`), the estimators a network engineer would use and the fitted OU line
(`baselines`), every choice made on validation (`selection`), the GRU correction over a baseline
(`pipeline.nn.delay_correction`, model in `pipeline.nn.delay_rnn`), the 95 % upper bound by adaptive conformal
inference (`conformal`), the log-normal mixture of the marginal (`marginal`), the reply-gap posterior
(`gap`), the block-bootstrap scores and the real traces' hindsight references (`scoring`) and the synthetic
regimes' bound and reference predictor (`oracle`)."""
