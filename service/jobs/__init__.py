"""Jobs: the worker and job kinds (train, rebuild maps, pretrain); imports every room but api."""
