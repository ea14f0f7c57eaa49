"""The embedded store (SQLite in the data directory), by what it stores: ``shapes`` (content,
owners, labels, representations), ``self_terms`` (the cache of <S,S>), ``jobs`` (jobs, their
tiles and results); ``schema`` holds the tables and their migrations, ``database`` the
``Store`` that joins them, ``directory`` the data directory and its lock."""
