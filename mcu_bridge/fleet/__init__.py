"""Running many robots: `certs` makes a fleet's CA and identities, `router`
runs a Zenoh router with the policy those identities imply."""
