"""Infrastructure shared by labelgen and occnet, named for what it holds: `errors` (the typed errors
a front end reports as one line), `atomic` (writes that leave the old output or the whole new one),
`locks` (one writer per output), `hashing` (file digests that identify models in results) and
`colors` (the paper's class colours). Nothing here reads sensor data."""
