//! ciql's gRPC API, package `ciql.v1`: the code generated from `proto/ciql/v1/*.proto` and
//! the encoded file descriptor set for the reflection service. Shared by the server and the
//! thin client; it must stay free of libtorch, MuJoCo and storage dependencies.

// Generated code: prost keeps a message oneof's variants inline (a job snapshot beside small
// events), which is what its users match on.
#[allow(clippy::large_enum_variant)]
pub mod v1 {
    tonic::include_proto!("ciql.v1");

    /// Encoded `FileDescriptorSet` of every ciql.v1 file, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/ciql_v1_descriptor.bin"));
}

#[cfg(test)]
mod tests {
    use prost::Message;

    #[test]
    fn descriptor_set_describes_the_v1_services() {
        let fds = prost_types::FileDescriptorSet::decode(super::v1::FILE_DESCRIPTOR_SET).unwrap();
        let services: Vec<String> = fds
            .file
            .iter()
            .filter(|f| f.package() == "ciql.v1")
            .flat_map(|f| f.service.iter().map(|s| format!("ciql.v1.{}", s.name())))
            .collect();
        for name in ["System", "Envs", "Datasets", "Jobs", "Policies", "Sweeps"] {
            assert!(services.contains(&format!("ciql.v1.{name}")), "{services:?}");
        }
    }
}
