method: crown
