"""The linear probe of an encoder's frozen features: ``linear`` (ridge regression to the driving state,
cross-validated over whole videos, with bootstrap intervals), ``references`` (the raw-pixel and
supervised reference rows), ``diagnostics`` (between-video share, participation ratio, top component,
dead units), ``curve`` (the probe of each pretraining snapshot against steps)."""
