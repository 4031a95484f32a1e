"""`rbencore-nav convert`: the dispatcher (`command`) and one module per dataset."""
