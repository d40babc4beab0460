"""The Lorenz benchmarks of the ensemble filters (``wasserstein-est lorenz``): DAPPER's
``sakov2012`` (Lorenz-63) and ``sakov2008`` (Lorenz-96) settings as data, the methods as
configured entries, trials on the campaign engine, DAPPER's statistics, a summary and a figure."""
