"""tagvio services: each a package with a README, a pure core and a thin Zenoh adapter."""
