"""Jobs as rows (train, rebuild_maps, pretrain), claimed atomically by any number of workers."""
