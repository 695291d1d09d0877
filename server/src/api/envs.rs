//! `ciql.v1.Envs`: the environments this build simulates, described for a caller's own loop.
use ciql_proto::v1::{
    EnvSpec, GetEnvRequest, ListEnvsRequest, ListEnvsResponse, envs_server::Envs,
};
use tonic::{Request, Response, Status};

use super::convert::{env_spec_to_pb, known_env};
use crate::sim::registry;

#[derive(Debug, Default)]
pub struct EnvsApi;

#[tonic::async_trait]
impl Envs for EnvsApi {
    async fn list(
        &self,
        _: Request<ListEnvsRequest>,
    ) -> Result<Response<ListEnvsResponse>, Status> {
        let envs = registry::ENV_IDS
            .iter()
            .map(|id| registry::spec(id).map(|s| env_spec_to_pb(&s)))
            .collect::<Result<_, _>>()?;
        Ok(Response::new(ListEnvsResponse { envs }))
    }

    async fn get(&self, request: Request<GetEnvRequest>) -> Result<Response<EnvSpec>, Status> {
        let spec = known_env(&request.into_inner().id)?;
        Ok(Response::new(env_spec_to_pb(&spec)))
    }
}
