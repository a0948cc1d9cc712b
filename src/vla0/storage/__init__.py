"""Output folders: the lock, JSON records, file copies, the folder claim."""
