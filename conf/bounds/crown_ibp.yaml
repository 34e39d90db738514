method: crown-ibp
